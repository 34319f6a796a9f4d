"""A tiny real zoo, built once per test session: the pretrained-zoo tests and the start-up test share it.

A 600-transition ``hopper-medium`` (rolled out by the shipped behaviour policy, with ``data make``'s
defaults so that remaking it gives the same digest), an IQL guidance, DQL GFDT on it and DQL joint,
each trained for a few steps at width 16 (GFDT with a one-point learning curve) and evaluated for two
episodes; then ``build_zoo`` writes the
bundle and the index. The source hub also holds what a build must refuse or tell apart: a DQL BC model
that was never evaluated, and a second IQL guidance (seed 0, other steps) whose only stored evaluation
is a composition with the joint model.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

from modhub.hub import Hub

DATASET = "hopper-medium-n600"
ENTRIES = ("tiny-iql=guidance:iql", "tiny-gfdt=diffusion:dql:gfdt:iql", "tiny-joint=diffusion:dql:joint")
TINY = {"hidden": 16}


@dataclass(frozen=True)
class TinyZoo:
    """The source hub, the zoo folder built from it, and the refs of what it holds."""

    source: Path
    zoo: Path
    refs: dict[str, str]

    def copy(self, dest: Path) -> TinyZoo:
        """A private copy of the zoo folder (for tests that damage it)."""
        shutil.copytree(self.zoo, dest)
        return TinyZoo(self.source, dest, self.refs)


@pytest.fixture(scope="session")
def tiny_zoo(tmp_path_factory: pytest.TempPathFactory) -> TinyZoo:
    root = tmp_path_factory.mktemp("tiny-zoo")
    refs: dict[str, str] = {}
    with Hub(home=root / "source") as hub:
        data = hub.make_dataset("hopper-medium", size=600, seed=0)
        iql = hub.train_guidance(data.ref, algo="iql", steps=20, seed=0, **TINY)
        (gfdt, *_) = hub.train_diffusion(data.ref, algo="dql", mode="gfdt", guidance_ref=iql.ref, steps=10, seed=0,
                                         eval_every=10, eval_episodes=1, eval_envs=1, **TINY)  # with a curve
        joint, critic = hub.train(data.ref, algo="dql", steps=10, seed=0, **TINY)
        (bc, *_) = hub.train_diffusion(data.ref, algo="dql", mode="bc", steps=5, seed=0, **TINY)
        other = hub.train_guidance(data.ref, algo="iql", steps=21, seed=0, name=f"{DATASET}-iql-b", **TINY)
        for ref in (gfdt.ref, joint.ref):
            hub.evaluate(ref, episodes=2, seed=0, num_envs=2)
        hub.evaluate((other.ref, joint.ref), episodes=1, seed=0, num_envs=1)
        refs.update(dataset=data.ref, iql=iql.ref, gfdt=gfdt.ref, joint=joint.ref, critic=critic.ref, bc=bc.ref,
                    other=other.ref)
        hub.build_zoo(list(ENTRIES), root / "zoo", dataset=DATASET, command="tiny zoo of tests/zoofixtures.py")
    return TinyZoo(source=root / "source", zoo=root / "zoo", refs=refs)
