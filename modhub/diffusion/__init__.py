"""Noise schedules and samplers, separate from the networks (the diffusers model/scheduler split).

Submodules: ``configs`` (schedule and sampler configs, torch-free: what a manifest records),
``schedules`` (:class:`~modhub.diffusion.schedules.NoiseSchedule`, built from a schedule config),
``losses`` (ε-prediction BC loss, EDP's one-step action), ``samplers`` (DDPM, DDIM,
DPM-Solver++(2M)), ``types`` (the denoiser protocol and the per-step hook).
"""
