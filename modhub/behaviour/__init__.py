"""Online behaviour training: the SAC policies that make modhub's datasets by rollout.

A different job from offline training (:mod:`modhub.training`): its own runner with exact resume
(:mod:`.trainer`), replay buffer, suite and shipping of the policies as small safetensors assets
(:mod:`.collect`), over the SAC learner (:mod:`.sac`).
"""
