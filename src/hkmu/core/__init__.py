"""Shared math and errors: screws (twists, wrenches, adjoints, rotations), small batched linear
algebra, the distributions, and the one exception type for user errors.
"""
