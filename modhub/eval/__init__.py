"""Rollouts in gymnasium MuJoCo environments and D4RL-normalised scores.

Public API: :func:`make_env`, :class:`EnvSpec`, :func:`env_spec` (environments);
:class:`Policy`, :class:`TorchPolicy`, :class:`RandomPolicy` (what gets rolled out);
:func:`run_episodes`, :func:`collect_transitions` (the vectorised engine).
Submodules import gymnasium/MuJoCo lazily, so importing this package never needs them.
"""

from modhub.eval.envs import EnvSpec, env_spec, make_env
from modhub.eval.policy import EpisodeAwarePolicy, Policy, RandomPolicy, TorchPolicy
from modhub.eval.rollout import EpisodeStats, Transitions, collect_transitions, run_episodes

__all__ = [
    "EnvSpec",
    "EpisodeAwarePolicy",
    "EpisodeStats",
    "Policy",
    "RandomPolicy",
    "TorchPolicy",
    "Transitions",
    "collect_transitions",
    "env_spec",
    "make_env",
    "run_episodes",
]
