"""Offline datasets: the in-memory dataset, digests, normalisation stats, sketches, importers and D4RL-
style generation.
"""
