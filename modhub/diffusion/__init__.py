"""Noise schedules and samplers, separate from the networks (the diffusers model/scheduler split)."""
