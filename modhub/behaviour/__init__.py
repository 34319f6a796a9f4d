"""Online behaviour training: the SAC policies that make modhub's datasets by rollout.

A different job from offline training (:mod:`modhub.training`): its own runner with exact resume
(:mod:`.trainer`), replay buffer, suite and shipping of the policies as small safetensors assets
(:mod:`.collect`), over the SAC learner (:mod:`.sac`).
"""

from __future__ import annotations

from types import ModuleType


def data_recipe(name: str) -> ModuleType:
    """The module whose ``make_dataset(name, size, seed)`` and ``RECIPE_VERSION`` make the dataset ``name``.

    One place that says which shipped policy makes which name: the goal-reaching ant and its maze
    planner for ``antmaze-*`` (:mod:`.antmaze`), else the locomotion SAC policies (:mod:`.collect`).
    """
    from modhub.data.domains import ANTMAZE_TASKS

    if name in ANTMAZE_TASKS:
        from modhub.behaviour import antmaze

        return antmaze
    from modhub.behaviour import collect

    return collect
