"""D4RL-style dataset recipes (modhub.behaviour.collect): structure, seeds, exact medium-replay, shipping."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gymnasium")

from modhub.behaviour import collect
from modhub.behaviour.trainer import CHECKPOINT_DIR, CHECKPOINTS, BehaviourConfig, BehaviourRun
from modhub.config import latest_checkpoint
from modhub.data.scores import normalized_score
from modhub.errors import ArtifactCorrupt, ConfigError, InvalidRef, NotFound

pytestmark = pytest.mark.gym


@pytest.fixture(scope="module")
def shipped(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A tiny real Hopper run, shipped (with wide-open bands) into a temporary assets folder."""
    root = tmp_path_factory.mktemp("ship")
    cfg = BehaviourConfig(env_id="Hopper-v5", seed=5, hidden=(32, 32), start_steps=100, batch_size=32,
                          eval_every=200, eval_episodes=2, snapshot_every=200, log_every=10_000)
    run = BehaviourRun.open(root / "run", cfg, log=lambda s: None)
    run.train(700)
    run.close()
    assets, bench = root / "assets", root / "bench"
    collect.ship("hopper", root / "run", assets_dir=assets, bench_dir=bench, medium_band=(-math.inf, math.inf),
                 expert_min=-math.inf, episodes=2, log=lambda s: None)
    return {"run": root / "run", "assets": assets, "bench": bench}


def test_names_and_parse() -> None:
    assert len(collect.DATASET_NAMES) == 15
    assert collect.parse_name("halfcheetah-medium-replay") == ("halfcheetah", "medium-replay")
    assert collect.parse_name("walker2d-medium-expert") == ("walker2d", "medium-expert")
    for bad in ("hopper", "hopper-med", "ant-medium", "hopper-medium-v2"):
        with pytest.raises(InvalidRef, match="hopper-medium-replay"):
            collect.parse_name(bad)


def test_random_halfcheetah_has_timeouts_not_terminals() -> None:
    ds = collect.make_dataset("halfcheetah-random", size=2500, num_envs=2)
    assert len(ds) == 2500
    assert not ds.terminals.any()
    assert np.flatnonzero(ds.timeouts).tolist() == [999, 1999, 2499]  # two time limits, then the size cut
    assert ds.num_episodes == 3 and ds.episode_lengths.tolist() == [1000, 1000, 500]
    np.testing.assert_array_equal(ds.observations[1:1000], ds.next_observations[:999])
    assert np.all(np.abs(ds.actions) <= 1.0)
    meta = ds.metadata
    assert meta["name"] == "halfcheetah-random" and meta["behaviour_policy"]["kind"] == "uniform-random"
    assert meta["env"]["env_id"] == "HalfCheetah-v5" and meta["env"]["mujoco_version"]
    assert meta["size"] == 2500 and meta["return_stats"]["episodes"] == 3
    assert meta["episode_seed_base"] == collect.level_seed_base(0, "random")


def test_random_hopper_terminals_apart_from_timeouts_and_seeded() -> None:
    a = collect.make_dataset("hopper-random", size=600, seed=1, num_envs=4)
    b = collect.make_dataset("hopper-random", size=600, seed=1, num_envs=1)
    c = collect.make_dataset("hopper-random", size=600, seed=2, num_envs=4)
    assert a.digest() == b.digest() != c.digest()
    assert a.terminals.sum() >= 10  # a random hopper falls within ~20-70 steps
    assert not np.any(a.terminals & a.timeouts)
    assert np.flatnonzero(a.timeouts).tolist() in ([], [599])  # only the size cut can be a timeout


def test_ship_writes_policies_recipe_curves(shipped: dict[str, Path]) -> None:
    assets = shipped["assets"]
    recipe = json.loads((assets / "hopper.json").read_text())
    assert recipe["format"] == collect.RECIPE_FORMAT and recipe["env_id"] == "Hopper-v5"
    assert recipe["train"]["seed"] == 5 and recipe["train"]["steps_trained"] >= 700
    assert set(recipe["policies"]) == {"medium", "expert"}
    for level in ("medium", "expert"):
        entry = recipe["policies"][level]
        assert (assets / entry["file"]).stat().st_size < 100_000
        assert entry["returns"]["sampled"]["episodes"] == 2
    # wide-open band: medium is the first snapshot with an eval
    assert recipe["policies"]["medium"]["step"] == 200
    assert "mujoco" in recipe["versions"] and "--seed 5" in recipe["command"]
    assert (shipped["bench"] / "Hopper-v5.png").stat().st_size > 1000
    assert (shipped["bench"] / "run.csv").read_text().startswith("step,")
    # re-shipping the same run keeps the files byte-identical (stable sha256, no git churn)
    collect.ship("hopper", shipped["run"], assets_dir=assets, bench_dir=shipped["bench"],
                 medium_band=(-math.inf, math.inf), expert_min=-math.inf, episodes=2, log=lambda s: None)
    again = json.loads((assets / "hopper.json").read_text())
    assert {k: v["sha256"] for k, v in again["policies"].items()} == \
        {k: v["sha256"] for k, v in recipe["policies"].items()}
    assert again["medium_replay"]["sha256"] == recipe["medium_replay"]["sha256"]


def test_medium_replay_is_exactly_the_training_buffer(shipped: dict[str, Path]) -> None:
    ds = collect.make_dataset("hopper-medium-replay", assets_dir=shipped["assets"])
    buf, _ = collect.buffer_dataset(shipped["run"], 200)
    assert len(ds) == 200 and ds.digest() == buf.digest()
    np.testing.assert_array_equal(ds.observations, buf.observations)
    assert ds.timeouts[-1] and ds.tail_length == 0  # the cut at the medium step is a timeout, not a terminal
    assert ds.metadata["behaviour_policy"]["kind"] == "sac-replay-buffer"
    assert ds.metadata["behaviour_policy"]["up_to_step"] == 200
    # a size keeps the most recent whole episodes only
    small = collect.make_dataset("hopper-medium-replay", size=60, assets_dir=shipped["assets"])
    assert len(small) <= 60 and small.num_episodes >= 1 and small.metadata["first_episode"] > 0
    np.testing.assert_array_equal(small.observations, ds.observations[len(ds) - len(small):])


def test_medium_and_medium_expert(shipped: dict[str, Path]) -> None:
    assets = shipped["assets"]
    med = collect.make_dataset("hopper-medium", size=400, assets_dir=assets, num_envs=4)
    again = collect.make_dataset("hopper-medium", size=400, assets_dir=assets, num_envs=4)
    assert med.digest() == again.digest() and med.metadata["num_envs"] == 4
    assert len(med) == 400 and not np.any(med.terminals & med.timeouts)
    bp = med.metadata["behaviour_policy"]
    assert bp["kind"] == "sac-actor" and bp["actions"] == "sampled" and bp["train_step"] == 200
    assert bp["sha256"] == collect.file_sha256(assets / "hopper-medium.safetensors")
    me = collect.make_dataset("hopper-medium-expert", size=400, assets_dir=assets, num_envs=4)
    med200 = collect.make_dataset("hopper-medium", size=200, assets_dir=assets).complete_episodes()
    exp200 = collect.make_dataset("hopper-expert", size=200, assets_dir=assets)
    assert len(me) == len(med200) + 200
    assert [p["digest"] for p in me.metadata["concat_of"]] == [med200.digest(), exp200.digest()]
    assert me.metadata["behaviour_policy"]["kind"] == "mixture"


def test_an_expert_from_a_forked_run_records_both_runs(shipped: dict[str, Path], tmp_path: Path) -> None:
    import shutil

    from modhub.behaviour.trainer import fork_run

    runs, assets, bench = tmp_path / "runs", tmp_path / "assets", tmp_path / "bench"
    shutil.copytree(shipped["run"], runs / "run", ignore=shutil.ignore_patterns("LOCK"))
    shutil.copytree(shipped["assets"], assets)
    before = json.loads((assets / "hopper.json").read_text())
    child = fork_run(runs / "run", runs / "run-auto", {"auto_alpha": True}, log=lambda s: None)
    forked_at = child.progress.step
    child.train(forked_at + 200)
    child.close()
    grandchild = fork_run(runs / "run-auto", runs / "run-lr", {"actor_lr": 3e-4}, log=lambda s: None)
    forked_again = grandchild.progress.step
    grandchild.train(forked_again + 200)
    grandchild.close()
    collect.ship("hopper", runs / "run-lr", levels=("expert",), assets_dir=assets, bench_dir=bench,
                 expert_min=-math.inf, episodes=2, extra_runs=[runs / "run"], log=lambda s: None)
    recipe = json.loads((assets / "hopper.json").read_text())
    expert = recipe["policies"]["expert"]
    assert expert["run"]["run"] == "run-lr" and expert["step"] > forked_again
    train = expert["run"]["train"]
    assert train["parent"]["run"] == "run-auto" and train["auto_alpha"] and train["actor_lr"] == 3e-4
    assert train["parent"]["config"]["parent"]["run"] == "run"
    # the command remakes the whole chain: the root run, each fork with only what it changed, each extension
    cmd = expert["run"]["command"].split("  &&  ")
    # the root run's non-default fields, each one shell word, so that the command remakes this run
    assert cmd[0].endswith(f"train --env Hopper-v5 --seed 5 --steps {forked_at} --set batch_size=32 "
                           "--set eval_episodes=2 --set eval_every=200 --set hidden=[32,32] --set log_every=10000 "
                           "--set snapshot_every=200 --set start_steps=100")
    assert cmd[1].endswith(f"{runs / 'run'} {runs / 'run-auto'} --set auto_alpha=true")
    assert cmd[2].endswith(f"train --run-dir {runs / 'run-auto'} --steps {forked_again}")
    assert cmd[3].endswith(f"{runs / 'run-auto'} {runs / 'run-lr'} --set actor_lr=0.0003")
    assert cmd[4].endswith(f"train --run-dir {runs / 'run-lr'} --steps {expert['run']['train']['steps_trained']}")
    assert cmd[5].endswith("--levels expert") and len(cmd) == 6
    # the medium policy, the medium-replay buffer and the top level still describe the run they came from
    assert recipe["policies"]["medium"] == before["policies"]["medium"]
    assert recipe["command"] == before["command"] and recipe["train"] == before["train"]
    assert recipe["medium_replay"] == before["medium_replay"] and recipe["other_runs"] == ["run"]
    ds = collect.make_dataset("hopper-expert", size=200, assets_dir=assets)
    assert ds.metadata["behaviour_policy"]["train_run"] == "run-lr"
    assert (bench / "run-lr.csv").exists() and (bench / "run.csv").exists()


def test_measure_run_matches_ship_and_skips_what_it_measured(shipped: dict[str, Path], tmp_path: Path) -> None:
    out, logs = tmp_path / "measured.json", []
    got = collect.measure_run(shipped["run"], from_step=400, episodes=2, out=out, log=logs.append)
    assert sorted(got, key=int) == ["400", "600"] and len(logs) == 2
    snap = collect.measure_snapshot(shipped["run"] / "snapshots" / "actor-step000000600.safetensors", "Hopper-v5", 2)
    assert got["600"] == snap.as_json() and json.loads(out.read_text()) == got
    again = collect.measure_run(shipped["run"], from_step=200, episodes=2, out=out, log=logs.append)
    assert sorted(again, key=int) == ["200", "400", "600"] and len(logs) == 3  # only 200 was new


def test_expert_candidates_are_ranked_by_measured_returns(shipped: dict[str, Path], tmp_path: Path) -> None:
    """A measure_run result outranks the 5-episode curve; the chosen snapshot is still measured afresh."""
    run = shipped["run"]
    late = sorted((r["sampled_mean"], int(r["step"])) for r in collect.load_curve(run) if r["step"] >= 300)
    (_, curve_worst), (_, curve_best) = late[0], late[-1]
    path, m = collect.choose_expert(run, -math.inf, episodes=2, tries=1, log=lambda s: None)
    assert m.step == curve_best
    measured = {str(curve_worst): {"sampled": {"mean": 1e9, "std": 0.0, "episodes": 2}}}
    path, m = collect.choose_expert(run, -math.inf, episodes=2, tries=1, measured=measured, log=lambda s: None)
    assert m.step == curve_worst and path.name == f"actor-step{curve_worst:09d}.safetensors"
    assert m == collect.measure_snapshot(path, "Hopper-v5", 2)  # the ranking estimate is not what is recorded
    # ship records the measurement in the commands that remake the choice
    import shutil

    assets, out = tmp_path / "assets", tmp_path / "measured.json"
    shutil.copytree(shipped["assets"], assets)
    with pytest.raises(NotFound, match="collect measure --out"):
        collect.ship("hopper", run, levels=("expert",), assets_dir=assets, bench_dir=tmp_path / "bench",
                     expert_min=-math.inf, episodes=2, measured=out, log=lambda s: None)
    out.write_text(json.dumps(measured))
    recipe = collect.ship("hopper", run, levels=("expert",), assets_dir=assets, bench_dir=tmp_path / "bench",
                          expert_min=-math.inf, episodes=2, measured=out, log=lambda s: None)
    assert recipe["policies"]["expert"]["step"] == curve_worst
    cmd = recipe["policies"]["expert"]["run"]["command"].split("  &&  ")
    assert cmd[-2].endswith(f"measure {run} --from-step {curve_worst} --episodes 2 --out {out}")
    assert cmd[-1].endswith(f"--levels expert --measured {out}")


def test_ship_writes_nothing_when_a_level_cannot_be_shipped(shipped: dict[str, Path], tmp_path: Path) -> None:
    """A snapshot past the last checkpoint (a stopped run) is refused before any asset is rewritten."""
    import shutil

    run, assets = tmp_path / "run", tmp_path / "assets"
    shutil.copytree(shipped["run"], run, ignore=shutil.ignore_patterns("LOCK"))
    shutil.copytree(shipped["assets"], assets)
    ckpt = latest_checkpoint(run / CHECKPOINT_DIR, CHECKPOINTS)
    assert ckpt is not None
    state_path = ckpt / "state.json"
    state = json.loads(state_path.read_text())
    state_path.write_text(json.dumps(state | {"step": 300}))  # as if the run died after its 300-step checkpoint
    before = {f.name: (f.stat().st_mtime_ns, f.read_bytes()) for f in assets.iterdir()}
    with pytest.raises(ConfigError, match=r"newer than the run's last checkpoint \(step 300\)"):
        collect.ship("hopper", run, assets_dir=assets, bench_dir=tmp_path / "bench", medium_band=(-math.inf, math.inf),
                     expert_min=-math.inf, episodes=2, log=lambda s: None)
    with pytest.raises(ConfigError, match="only medium and expert"):
        collect.ship("hopper", run, levels=("medium", "random"), assets_dir=assets, bench_dir=tmp_path / "bench",
                     log=lambda s: None)
    assert {f.name: (f.stat().st_mtime_ns, f.read_bytes()) for f in assets.iterdir()} == before


def test_tampered_assets_are_refused(shipped: dict[str, Path], tmp_path: Path) -> None:
    import shutil

    assets = tmp_path / "assets"
    shutil.copytree(shipped["assets"], assets)
    with np.load(assets / "hopper-medium-replay.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["actions"] = arrays["actions"].copy()
    arrays["actions"][5] *= -1
    with open(assets / "hopper-medium-replay.npz", "wb") as f:
        np.savez_compressed(f, **arrays)
    with pytest.raises(ArtifactCorrupt, match="sha256"):
        collect.make_dataset("hopper-medium-replay", assets_dir=assets)
    with pytest.raises(NotFound, match="ship"):
        collect.make_dataset("walker2d-expert", assets_dir=assets)
    # physics that does not match the recorded episode ends is an error, not a different dataset
    recipe = json.loads((assets / "hopper.json").read_text())
    with pytest.raises(ArtifactCorrupt, match="physics differs"):
        collect.replay_actions("Hopper-v5", recipe["train"]["seed"] + 1, arrays["actions"],
                               arrays["episode_lengths"])


SHIPPED = [f for f in collect.FAMILIES if (collect.ASSETS_DIR / f"{f}.json").exists()]


@pytest.mark.slow
@pytest.mark.parametrize("family", SHIPPED or ["(none shipped)"])
def test_shipped_policies_score_like_d4rl(family: str) -> None:
    """Random data scores near 0 and expert data near 100 (D4RL-normalised) for the shipped policies.

    "Near 100" is the expert threshold's own score: D4RL's reference expert returns are above its
    expert *data* for HalfCheetah (12135 against the data's ~10656, normalised 89), and the
    threshold the issue sets (sampled return >= 10000) normalises to 82.8; Hopper's 3000 gives 92.8,
    Walker2d's 4300 gives 93.6. The expert data must score within 3 points of its threshold.
    """
    if family not in collect.FAMILIES:
        pytest.skip("no behaviour policies shipped yet")
    shipped = json.loads((collect.ASSETS_DIR / f"{family}.json").read_text())["policies"]
    if not {"medium", "expert"} <= set(shipped):
        pytest.skip(f"{family}: only {sorted(shipped)} shipped so far (training continues)")
    rnd = collect.make_dataset(f"{family}-random", size=20_000)
    exp = collect.make_dataset(f"{family}-expert", size=20_000)
    med = collect.make_dataset(f"{family}-medium", size=20_000)
    assert abs(rnd.metadata["return_stats"]["normalized_mean"]) < 10
    floor = float(normalized_score(collect.FAMILIES[family], collect.EXPERT_MIN[family]))
    assert exp.metadata["return_stats"]["normalized_mean"] > max(floor - 3.0, 75.0)
    lo, hi = collect.MEDIUM_BANDS[family]
    assert 0.85 * lo <= med.metadata["return_stats"]["return_mean"] <= 1.15 * hi
