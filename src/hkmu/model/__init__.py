"""The error model and the exact model: the closures, the linear map from source errors to the
tool's error, its exact nonlinear counterpart, built machines, their exact motion and corrected
commands.
"""
