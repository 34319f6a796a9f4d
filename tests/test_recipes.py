"""The recipe registry (modhub.algos.recipes): built-in entries, lookups, and a new recipe seen by CLI, loop and bench.

The toy recipe below is a whole recipe in one place (a config with ``create`` and an algorithm
with its step), registered with ``@recipe``: the command line trains it, the loop runs it, the
hub stores it and ``bench speed`` builds it, with no other file touched.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, Literal

import pytest
from torch import Tensor
from typer.testing import CliRunner

from modhub.algos.actor import ActorConfig
from modhub.algos.base import DiffusionRecipe, DiffusionRecipeConfig
from modhub.algos.common import widen
from modhub.algos.policy import InferenceConfig
from modhub.algos.recipes import RecipeSpec, RunFacts, get_recipe, recipe, recipes, unregister
from modhub.artifacts.codecs import dataset_to_artifact
from modhub.cli import app
from modhub.data.synthetic import toy_dataset
from modhub.diffusion.schedules import VPScheduleConfig
from modhub.errors import ConfigError
from modhub.guidance.capabilities import Q_GRAD, Q, V
from modhub.hub import Hub
from modhub.nn.denoisers import DQLDenoiserConfig
from modhub.training.request import TrainRequest

runner = CliRunner()


class ToyConfig(DiffusionRecipeConfig):
    """A BC-only diffusion recipe: the smallest thing a recipe can be."""

    algo: Literal["toybc"] = "toybc"

    @classmethod
    def create(cls, obs_dim: int, act_dim: int, *, mode: str = "bc", hidden: int | None = None, steps: int = 3,
               **overrides: object) -> ToyConfig:
        actor = ActorConfig(denoiser=widen(DQLDenoiserConfig.original(obs_dim, act_dim), hidden),
                            schedule=VPScheduleConfig(steps=steps))
        return cls.model_validate({"obs_dim": obs_dim, "act_dim": act_dim, "mode": mode, "actor": actor,
                                   "inference": InferenceConfig().without_critic(), **overrides})


class Toy(DiffusionRecipe):
    config: ToyConfig

    @classmethod
    def create_config(cls, spec: RecipeSpec, facts: RunFacts) -> ToyConfig:
        spec.refuse("eta", "warmup_steps")
        return ToyConfig.create(facts.obs_dim, facts.act_dim, mode=str(spec.mode), hidden=spec.hidden,
                                **({"steps": spec.diffusion_steps} if spec.diffusion_steps else {}))

    def update(self, batch: Mapping[str, Tensor], step: int) -> dict[str, Tensor]:
        bc = self.actor.bc_terms(batch["obs"], batch["act"]).loss
        self.actor.step(bc)
        return {"bc_loss": bc.detach()}


@pytest.fixture()
def toy_recipe() -> Iterator[None]:
    recipe("toybc", config=ToyConfig, writes="diffusion", modes={"bc": None}, cases=("bc",),
           summary="a BC-only toy recipe")(Toy)
    yield
    unregister("toybc")


def test_builtin_recipes_and_what_each_mode_needs() -> None:
    found = recipes()
    assert {"dql", "edp", "idql", "iql", "td"} <= set(found)
    assert set(recipes("diffusion")) >= {"dql", "edp", "idql"} and set(recipes("guidance")) >= {"iql", "td"}
    dql, idql = get_recipe("dql"), get_recipe("idql")
    assert dql.needs("gfdt") == {Q, Q_GRAD} and dql.needs("gai") == {Q} and dql.needs("joint") is None
    assert idql.needs("unfreeze") == {Q, V} and idql.needs("gfdt") == {Q} and idql.needs("bc") is None
    assert (dql.critic, dql.guidance, idql.critic, idql.guidance) == ("td", "td", "iql", "iql")
    assert get_recipe("td").cases == ("stage1", "policy") and get_recipe("iql").modes == {}
    with pytest.raises(ConfigError, match="unknown diffusion algorithm 'iql'; choose one of"):
        get_recipe("iql", "diffusion")
    with pytest.raises(ConfigError, match="unknown mode 'sideways' for dql"):
        dql.check_mode("sideways")
    with pytest.raises(ConfigError, match="already registered"):
        recipe("dql", config=ToyConfig, writes="diffusion", summary="x")(Toy)
    with pytest.raises(ConfigError, match="unknown mode"):
        recipe("bad", config=ToyConfig, writes="diffusion", modes={"upside": None}, summary="x")(Toy)
    with pytest.raises(ConfigError, match=r"unknown critic capabilities \['telepathy'\]"):
        recipe("bad", config=ToyConfig, writes="diffusion", modes={"gfdt": frozenset({"telepathy"})}, summary="x")(Toy)
    assert "bad" not in recipes()


def test_a_request_routes_every_field_and_refuses_unknown_ones() -> None:
    req = TrainRequest.of(algo="dql", mode="gfdt", steps=5, eta=0.25, hidden=8, seeds="0,2", guidance="g:v1")
    assert (req.recipe.eta, req.recipe.hidden, req.options.seeds, req.guidance) == (0.25, 8, (0, 2), "g:v1")
    with pytest.raises(ConfigError, match="unknown training option 'etta'"):
        TrainRequest.of(algo="dql", steps=5, etta=1.0)
    with pytest.raises(ConfigError, match="distinct"):
        TrainRequest.of(algo="dql", steps=5, seeds="1,1")
    with pytest.raises(ConfigError, match="no η to set"):
        get_recipe("idql").configure(RecipeSpec(algo="idql", mode="joint", eta=1.0), RunFacts(3, 2))
    with pytest.raises(ConfigError, match="--backup max-q is a TD target"):
        get_recipe("iql").configure(RecipeSpec(algo="iql", backup="max-q"), RunFacts(3, 2))


def test_eta_travels_from_the_request_into_the_one_config_field() -> None:
    facts = RunFacts(11, 3, task="hopper-medium")
    published = get_recipe("dql").configure(RecipeSpec(algo="dql", mode="joint"), facts)
    asked = get_recipe("dql").configure(RecipeSpec(algo="dql", mode="joint", eta=0.3, warmup_steps=10), facts)
    assert published.eta == 1.0 and asked.eta == 0.3 and asked.eta_at(5) == pytest.approx(0.15)
    algorithm = get_recipe("dql").build(asked)
    assert not hasattr(algorithm.q_loss.config, "eta")  # the loss object holds no weight of its own
    edp = get_recipe("edp").configure(RecipeSpec(algo="edp", mode="gfdt", overrides={"eta": 0.5}),
                                      RunFacts(11, 3, critic=published.critic))
    assert edp.eta == 0.5 and not hasattr(edp.q_loss(), "alpha")  # --set eta=... still works
    with pytest.raises(ConfigError, match="BC alone"):
        get_recipe("dql").configure(RecipeSpec(algo="dql", mode="bc", warmup_steps=3), facts)


def test_a_registered_toy_recipe_is_seen_by_cli_hub_loop_and_bench(toy_recipe: None, tmp_path: Path) -> None:
    home = tmp_path / "hub"
    with Hub(home=home) as h:
        h.push("dataset", "toy", dataset_to_artifact(toy_dataset(6, obs_dim=3, act_dim=2, max_len=15)))

    def run(*args: str) -> Any:
        return runner.invoke(app, [*args, "--home", str(home)], prog_name="modhub")

    res = run("train-diffusion", "--algo", "toybc", "--mode", "bc", "--dataset", "toy", "--hidden", "8",
              "--batch-size", "8", "--steps", "2", "--json")
    assert res.exit_code == 0, res.stderr
    doc = json.loads(res.stdout)
    assert doc["ref"] == "diffusion/toy-toybc-bc:v1"
    manifest = doc["versions"][0]["manifest"]
    assert manifest["algo"] == "toybc" and manifest["training"]["recipe"]["algo"] == "toybc"
    assert manifest["metrics"]["steps"] == 2.0
    res = run("train-diffusion", "--algo", "toybc", "--mode", "joint", "--dataset", "toy", "--steps", "2")
    assert res.exit_code == 2 and "unknown mode 'joint' for toybc; choose one of bc" in res.stderr
    res = run("train-diffusion", "--algo", "toybc", "--mode", "bc", "--dataset", "toy", "--steps", "2", "--eta", "1")
    assert res.exit_code == 2 and "takes no eta" in res.stderr
    listed = json.loads(run("recipes", "--json").stdout)["recipes"]
    assert {"name": "toybc", "writes": "diffusion", "summary": "a BC-only toy recipe", "modes": {"bc": None},
            "critic": None, "guidance": None} in listed

    from modhub.bench.speed import SpeedConfig, build_algorithm
    from modhub.bench.sweep import parse_config

    built = build_algorithm("toybc", "bc", SpeedConfig.quick_preset(obs_dim=3, act_dim=2, hidden=8))
    assert isinstance(built, Toy) and built.config.mode == "bc"
    sweep = parse_config({"name": "t", "envs": ["hopper"], "datasets": ["medium"], "seeds": [0],
                          "algos": {"toybc": ["bc"]}, "guidance": {"steps": 1}, "train": {"steps": 1}})
    assert sweep.algos == {"toybc": ["bc"]}
