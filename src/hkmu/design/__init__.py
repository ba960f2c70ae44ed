"""Design: the tolerances that meet a specification at least cost -- sensitivities, allocation with
the Monte Carlo check, after compensation or calibration, and the tolerances the paper implies.
"""
