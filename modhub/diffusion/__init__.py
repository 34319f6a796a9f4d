"""Noise schedules and samplers, separate from the networks (the diffusers model/scheduler split).

Submodules: ``schedules`` (configs and :class:`~modhub.diffusion.schedules.NoiseSchedule`),
``losses`` (ε-prediction BC loss, EDP's one-step action), ``samplers`` (DDPM, DDIM,
DPM-Solver++(2M)), ``types`` (the denoiser protocol and the per-step hook).
"""
