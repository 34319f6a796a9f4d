"""Rollouts in gymnasium MuJoCo environments and D4RL-normalised scores."""
