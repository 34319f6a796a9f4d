"""The one training loop: seeding, EMA, clipping, checkpoints, exact resume, divergence guard. Writes
artifacts; publishing is the caller's.
"""
