"""Pairing guidance with diffusion models, and the alignment checks that decide whether a pairing can work.

Pure: never opens the database.
"""
