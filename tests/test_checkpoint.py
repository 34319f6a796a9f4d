"""Checkpoints: exact round trips without pickle, tamper detection, refusal of non-safetensors, pruning."""

from __future__ import annotations

import json
import pickle
import random
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from modhub.errors import ArtifactCorrupt, ConfigError, NotFound, UnsafeFormat
from modhub.nn.ema import EMA, EMAConfig
from modhub.training.checkpoint import (
    CHECKPOINTS,
    INDEX_FILE,
    STATE_FILE,
    TENSORS_FILE,
    capture_rng_state,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    save_checkpoint,
)


def _setup(seed: int) -> tuple[nn.Module, torch.optim.Optimizer, torch.optim.lr_scheduler.LRScheduler, EMA]:
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(3, 8), nn.LayerNorm(8), nn.Mish(), nn.Linear(8, 1))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-2, betas=(0.8, 0.95), weight_decay=0.01)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=50)
    ema = EMA(net, EMAConfig(decay=0.9))
    return net, opt, sched, ema


def _train(net: nn.Module, opt: torch.optim.Optimizer, sched: torch.optim.lr_scheduler.LRScheduler, ema: EMA,
           steps: range) -> None:
    for step in steps:
        x = torch.randn(16, 3)
        loss = (net(x) - x.sum(1, keepdim=True)).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        ema.update(step)


def test_round_trip_continues_bit_identically(tmp_path: Path) -> None:
    net, opt, sched, ema = _setup(0)
    _train(net, opt, sched, ema, range(5))
    replay = torch.arange(12, dtype=torch.float32).reshape(4, 3)
    extra = {"counter": 7, "pair": (1, 2.5), "ints": {3: "x"}, "arr": np.arange(4, dtype=np.uint32),
             "t": torch.tensor([1.0, float("inf")]), "nan": float("nan"), "none": None}
    path = save_checkpoint(tmp_path, 5, modules={"net": net}, optimizers={"opt": opt}, schedulers={"sched": sched},
                           emas={"net_ema": ema}, extra_state=extra, tensors={"replay/obs": replay})
    _train(net, opt, sched, ema, range(5, 10))
    reference = {k: v.clone() for k, v in net.state_dict().items()}
    reference_ema = {k: v.clone() for k, v in ema.module.state_dict().items()}

    net2, opt2, sched2, ema2 = _setup(1)  # other initial weights: everything must come from the file
    ck = load_checkpoint(path, modules={"net": net2}, optimizers={"opt": opt2}, schedulers={"sched": sched2},
                         emas={"net_ema": ema2}, restore_rng=True)
    assert ck.step == 5 and ck.module_names == ("net",)
    assert torch.equal(ck.tensors["replay/obs"], replay)
    assert ck.extra_state["counter"] == 7 and ck.extra_state["pair"] == (1, 2.5)
    assert ck.extra_state["ints"] == {3: "x"} and ck.extra_state["none"] is None
    assert ck.extra_state["arr"].dtype == np.uint32 and list(ck.extra_state["arr"]) == [0, 1, 2, 3]
    assert torch.equal(ck.extra_state["t"], extra["t"]) and np.isnan(ck.extra_state["nan"])
    assert opt2.param_groups[0]["betas"] == (0.8, 0.95)
    _train(net2, opt2, sched2, ema2, range(5, 10))
    for k, v in reference.items():
        assert torch.equal(net2.state_dict()[k], v), k
    for k, v in reference_ema.items():
        assert torch.equal(ema2.module.state_dict()[k], v), k
    assert sched2.get_last_lr() == sched.get_last_lr()


def test_rng_states_are_restored(tmp_path: Path) -> None:
    torch.manual_seed(3)
    np.random.seed(3)
    random.seed(3)
    path = save_checkpoint(tmp_path, 0)
    want = (torch.rand(3), np.random.rand(3), random.random())
    torch.manual_seed(99)
    np.random.seed(99)
    random.seed(99)
    load_checkpoint(path, restore_rng=True)
    got = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(got[0], want[0]) and np.array_equal(got[1], want[1]) and got[2] == want[2]
    assert set(capture_rng_state()) >= {"python", "numpy", "torch"}


def test_no_pickle_on_disk(tmp_path: Path) -> None:
    net, opt, sched, ema = _setup(0)
    _train(net, opt, sched, ema, range(2))
    path = save_checkpoint(tmp_path, 2, modules={"net": net}, optimizers={"opt": opt})
    assert sorted(p.name for p in path.iterdir()) == sorted([TENSORS_FILE, STATE_FILE, INDEX_FILE])
    json.loads((path / STATE_FILE).read_text())  # plain JSON
    from safetensors.torch import load_file

    assert any(k.startswith("optim/opt/state") for k in load_file(path / TENSORS_FILE))


@pytest.mark.parametrize("target", [TENSORS_FILE, STATE_FILE])
def test_tampering_is_detected(tmp_path: Path, target: str) -> None:
    net, opt, _, _ = _setup(0)
    path = save_checkpoint(tmp_path, 1, modules={"net": net}, optimizers={"opt": opt})
    f = path / target
    data = bytearray(f.read_bytes())
    data[-3] ^= 0x01
    f.write_bytes(bytes(data))
    with pytest.raises(ArtifactCorrupt, match=target):
        load_checkpoint(path, modules={"net": net})


def test_pickles_and_foreign_files_are_refused(tmp_path: Path) -> None:
    net, _, _, _ = _setup(0)
    pt = tmp_path / "model.pt"
    pt.write_bytes(pickle.dumps({"w": [1, 2, 3]}))
    with pytest.raises(UnsafeFormat, match=r"model\.pt"):
        load_checkpoint(pt)
    # A pickle swapped in with a matching index entry is refused by its magic bytes, never parsed.
    path = save_checkpoint(tmp_path / "c", 1, modules={"net": net})
    payload = pickle.dumps({"w": 1})
    (path / TENSORS_FILE).write_bytes(payload)
    index = json.loads((path / INDEX_FILE).read_text())
    import hashlib

    index["files"][TENSORS_FILE] = {"sha256": hashlib.sha256(payload).hexdigest(), "bytes": len(payload)}
    (path / INDEX_FILE).write_text(json.dumps(index))
    with pytest.raises(UnsafeFormat, match="is a pickle stream; refused without loading it"):
        load_checkpoint(path)
    with pytest.raises(NotFound):
        load_checkpoint(tmp_path / "nothing")
    (tmp_path / "half").mkdir()
    with pytest.raises(ArtifactCorrupt, match=INDEX_FILE):
        load_checkpoint(tmp_path / "half")


def test_keep_last_two_and_ignore_half_written(tmp_path: Path) -> None:
    net, _, _, _ = _setup(0)
    for step in (10, 20, 30):
        save_checkpoint(tmp_path, step, modules={"net": net}, keep=2)
    (tmp_path / ".tmp-crashed").mkdir()  # a save that died before its rename
    (tmp_path / "step-000000040").mkdir()  # no index: not a checkpoint
    assert [p.name for p in list_checkpoints(tmp_path, CHECKPOINTS)] == ["step-000000020", "step-000000030"]
    assert latest_checkpoint(tmp_path, CHECKPOINTS) == tmp_path / "step-000000030"
    # re-saving an existing step replaces it
    with torch.no_grad():
        net[0].weight.add_(1.0)
    save_checkpoint(tmp_path, 30, modules={"net": net})
    other, _, _, _ = _setup(5)
    load_checkpoint(tmp_path / "step-000000030", modules={"net": other})
    assert torch.equal(other[0].weight, net[0].weight)


def test_name_mismatches_and_unstorable_values_are_clear(tmp_path: Path) -> None:
    net, _, _, ema = _setup(0)
    path = save_checkpoint(tmp_path, 1, modules={"net": net}, emas={"e": ema})
    with pytest.raises(ConfigError, match="modules"):
        load_checkpoint(path, modules={"actor": net})
    with pytest.raises(ConfigError, match="EMA 'e'"):
        load_checkpoint(path, emas={"e": EMA(net, EMAConfig(decay=0.5))})
    with pytest.raises(ConfigError, match="object"):
        save_checkpoint(tmp_path, 2, extra_state={"fn": object()})
    with pytest.raises(ConfigError, match="name"):
        save_checkpoint(tmp_path, 2, modules={"a/b": net})


def test_each_layout_finds_only_its_own_complete_folders(tmp_path: Path) -> None:
    """The offline loop's and the behaviour trainer's checkpoints, found by the one finder, never mixed up."""
    from modhub.behaviour.trainer import CHECKPOINTS as BEHAVIOUR

    for name, marker in (("step-000000010", INDEX_FILE), ("step000000020", "state.json"),
                         ("step-000000030", STATE_FILE), ("step000000040", INDEX_FILE), ("step-12", INDEX_FILE)):
        (tmp_path / name).mkdir()
        (tmp_path / name / marker).write_text("{}")
    assert [p.name for p in list_checkpoints(tmp_path, CHECKPOINTS)] == ["step-000000010"]
    assert latest_checkpoint(tmp_path, BEHAVIOUR) == tmp_path / "step000000020"
    assert BEHAVIOUR.path(tmp_path, 7).name == "step000000007" and CHECKPOINTS.step_of("step-000001000") == 1000
    assert latest_checkpoint(tmp_path / "none", CHECKPOINTS) is None
