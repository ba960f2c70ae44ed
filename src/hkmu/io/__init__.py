"""What is written: files (CSV, JSON, matrices, atomically), the shared tables, the figures, the
study's report, and the forked children that draw figures while the study goes on.
"""
