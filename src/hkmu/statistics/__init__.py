"""What the error model says over a workspace: composite error indices, compensability,
residual errors after compensation, tolerance design.
"""
