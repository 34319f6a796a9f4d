"""Table 8 (guidance strength on expert Adroit): the η sweep's plan, its table, and the imported data it runs on."""

from __future__ import annotations

import importlib.util
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np
import pytest

from modhub import Hub
from modhub.bench import paper as pp
from modhub.bench.sweep import Cell, EtaSweep, parse_config, plan
from modhub.errors import ConfigError, NotFound

needs_robotics = pytest.mark.skipif(importlib.util.find_spec("gymnasium_robotics") is None,
                                    reason="needs gymnasium-robotics (pip install 'modhub[gym]')")

BASE = {"name": "x", "seeds": [0], "algos": {"dql": ["bc"]}, "guidance": {"steps": 2}, "train": {"steps": 2},
        "eval": {"episodes": 1}, "envs": ["pen"], "datasets": ["expert"]}


@pytest.fixture
def hub(tmp_path: Path) -> Iterator[Hub]:
    h = Hub(home=tmp_path / "home")
    yield h
    h.close()


def _pen_file(path: Path, n: int = 300, episode: int = 100) -> Path:
    """A small file in D4RL's Adroit v1 layout (pen: 45-d observations, 24-d actions, 100-step episodes)."""
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        f["observations"] = rng.normal(size=(n, 45)).astype(np.float32)
        f["actions"] = rng.uniform(-1, 1, (n, 24)).astype(np.float32)
        f["rewards"] = rng.normal(size=n).astype(np.float32)
        f["terminals"] = np.zeros(n, bool)
        f["timeouts"] = (np.arange(n) % episode) == episode - 1
    return path


def test_the_adroit_preset_plans_bc_and_one_joint_cell_per_eta() -> None:
    p = plan(pp.sweep_config(pp.get_preset("adroit")))
    modes = {(c.dataset, c.mode) for c in p.cells}
    assert modes == {(f"{t}-expert", m) for t in ("pen", "door", "hammer", "relocate")
                     for m in ("bc", "joint-eta0.05", "joint-eta0.1", "joint-eta1")}
    assert len(p.cells) == 48 and p.count("guidance") == 0 and p.count("members") == 16
    pen = {c.mode: p.tasks[c.diffusion_key] for c in p.cells if c.dataset == "pen-expert" and c.seed == 1}
    assert pen["joint-eta0.05"].spec["eta"] == 0.05 and pen["joint-eta1"].spec["eta"] == 1.0
    assert pen["joint-eta0.05"].spec["mode"] == "joint" and "eta" not in pen["bc"].spec
    members = {p.tasks[t.deps["members"]].label for t in pen.values()}
    assert members == {"pen-expert dql bc s0,1,2", "pen-expert dql joint eta=0.05 s0,1,2",
                       "pen-expert dql joint eta=0.1 s0,1,2", "pen-expert dql joint eta=1 s0,1,2"}


def test_eta_sweep_refusals() -> None:
    with pytest.raises(ConfigError, match="eta_sweep: idql has no guidance weight eta to sweep"):
        parse_config({**BASE, "eta_sweep": {"algo": "idql", "etas": [0.1]}}, source="test")
    with pytest.raises(ConfigError, match=r"eta_sweep lists an eta twice: \[0.1, 0.1\]"):
        parse_config({**BASE, "eta_sweep": {"etas": [0.1, 0.1]}}, source="test")
    with pytest.raises(ConfigError, match="greater than or equal to 0"):
        parse_config({**BASE, "eta_sweep": {"etas": [-1.0]}}, source="test")
    with pytest.raises(ConfigError, match="pen-expert are imported, not made: dataset_size 1000 cannot apply"):
        parse_config({**BASE, "dataset_size": 1000}, source="test")
    with pytest.raises(ConfigError, match=r"pen-medium: no such dataset .*Adroit, imported: pen, door"):
        parse_config({**BASE, "datasets": ["medium"]}, source="test")
    assert EtaSweep(etas=[0.0, 2.5]).label(2.5) == "joint-eta2.5"


def _cell(dataset: str, mode: str, seed: int) -> Cell:
    return Cell("grid", "pen", dataset, seed, "dql", mode, f"e-{dataset}-{mode}-{seed}", f"d-{mode}-{seed}")


def test_table_eta_on_hand_made_cells() -> None:
    scores = {"bc": [100.0, 110.0, 120.0], "joint-eta0.1": [101.0, 111.0, 121.0], "joint-eta1": [0.0, 2.0, 4.0]}
    cells = [(_cell("pen-expert", mode, s), {"score": v}, {}) for mode, vs in scores.items() for s, v in enumerate(vs)]
    md, findings = pp.table_eta(pp.Results(cells=cells), EtaSweep(etas=[0.1, 1.0]))
    assert md.splitlines()[0] == "| guidance weight | pen-expert |"
    assert "| η = 0 (BC) | 110.0 ± 24.8 (n=3) |" in md  # t(0.975, 2) = 4.303, s = 10
    assert "| η = 0.1 | 111.0 ± 24.8 (n=3) |" in md and "| η = 1 | 2.0 ± 5.0 (n=3) |" in md
    assert findings[0] == "pen-expert, η = 0.1 − BC (paired over seeds [0, 1, 2]): 1.0 ± 0.0 (n=3)."
    assert findings[1].startswith("pen-expert, η = 1 − BC (paired over seeds [0, 1, 2]): -108.0 ± ")
    assert findings[-1] == ("Paper (Table 8, expert Adroit; relocate / pen / hammer / door): BC 105.9 / 144.8 / "
                            "129.3 / 105.9; η = 0.05 and 0.1 within 1 point of BC except pen (141.9, 130.4); η = 1 "
                            "collapses: -0.3 / 36.7 / 0.1 / -0.1.")


def test_imported_dataset_is_found_by_task_name_and_checked(hub: Hub, tmp_path: Path) -> None:
    with pytest.raises(NotFound, match=r"pen-expert cannot be made here.*modhub data import pen-expert-v1\.hdf5"):
        hub.imported_dataset("pen-expert")
    with pytest.raises(ConfigError, match="'hopper-medium' is no Adroit task name"):
        hub.imported_dataset("hopper-medium")
    v = hub.import_dataset(_pen_file(tmp_path / "pen-expert-v1.hdf5"))
    assert v.name == "pen-expert-v1" and hub.imported_dataset("pen-expert").pinned_ref == v.pinned_ref
    # a file imported under the task's bare name wins, and its environment is checked
    hub.import_dataset(_pen_file(tmp_path / "pen-human-v1.hdf5"), name="door-expert")
    with pytest.raises(ConfigError, match="dataset/door-expert was imported for AdroitHandPen-v1, but door-expert "
                                          "is AdroitHandDoor-v1's task"):
        hub.imported_dataset("door-expert")


@pytest.mark.gym
@needs_robotics
def test_table8_end_to_end_on_an_imported_pen_file(_isolated_home: Path, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib", reason="figure 2 is drawn with matplotlib")
    with Hub(home=_isolated_home) as hub:
        hub.import_dataset(_pen_file(tmp_path / "pen-expert-v1.hdf5"))
    preset = pp.PaperPreset(name="micro-adroit", envs=("pen",), datasets=("expert",), dataset_size=None, seeds=(0,),
                            guidance_steps=4, steps=4, hidden=8, batch_size=16, eval_every=2, curve_episodes=1,
                            final_episodes=1, modes={"dql": ("bc",)}, cross=False, swaps=False,
                            eta_sweep={"algo": "dql", "mode": "joint", "etas": [0.1, 1.0]})
    rep = pp.run_paper(preset, out=tmp_path, home=_isolated_home, skip_table6=True,
                       command="modhub bench paper --preset adroit")
    assert not rep.missing, rep.missing
    t8 = (rep.out / "table8-guidance-strength.md").read_text(encoding="utf-8")
    assert "# Table 8: DQL (joint) at different guidance strengths η" in t8
    rows = [line for line in t8.splitlines() if line.startswith("| η = ")]
    assert [r.split(" |")[0] for r in rows] == ["| η = 0 (BC)", "| η = 0.1", "| η = 1"]
    assert all("(n=1)" in r for r in rows), rows
