"""Rollouts in gymnasium MuJoCo environments and D4RL-normalised scores.

Public API: :func:`make_env`, :class:`EnvSpec`, :func:`env_spec` (environments);
:class:`Policy`, :class:`TorchPolicy`, :class:`RandomPolicy` (what gets rolled out);
:func:`run_episodes`, :func:`collect_transitions` (the vectorised engine);
:func:`evaluate` -> :class:`EvalResult` (scores with a bootstrap CI); :func:`record_video` (GIF).
Submodules import gymnasium/MuJoCo lazily, so importing this package never needs them. Importing
it does default ``MUJOCO_GL`` to ``egl`` on a display-less Linux machine when MuJoCo is not loaded
yet (MuJoCo fixes its GL backend at import; see :func:`modhub.eval.envs.prefer_headless_gl`).
"""

from modhub.eval.envs import EnvSpec, env_spec, make_env, prefer_headless_gl
from modhub.eval.evaluate import EvalResult, bootstrap_ci, evaluate
from modhub.eval.policy import EpisodeAwarePolicy, Policy, RandomPolicy, TorchPolicy
from modhub.eval.rollout import EpisodeStats, Transitions, collect_transitions, run_episodes
from modhub.eval.video import VideoResult, record_video

prefer_headless_gl()

__all__ = [
    "EnvSpec",
    "EpisodeAwarePolicy",
    "EpisodeStats",
    "EvalResult",
    "Policy",
    "RandomPolicy",
    "TorchPolicy",
    "Transitions",
    "VideoResult",
    "bootstrap_ci",
    "collect_transitions",
    "env_spec",
    "evaluate",
    "make_env",
    "record_video",
    "run_episodes",
]
