"""Offline training: one typed request, the one loop, checkpoints and runs that write artifacts.

The loop owns seeding, EMA, clipping, checkpoints, exact resume and the divergence guard; a run
writes artifacts and publishing them is the caller's (the hub).
"""
