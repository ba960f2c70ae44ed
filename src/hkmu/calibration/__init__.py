"""Calibration: instruments and measurements, identifiability, campaign planning, the fit, and
the study of drawn, measured, calibrated and corrected machines.
"""
