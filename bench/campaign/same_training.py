r"""Does another commit train what this one does? Tiny runs of every recipe and mode, one digest per artifact.

Why: a campaign may move to a newer pin without rerunning its cells only if the newer code trains the same
numbers (bench/campaign/README.md: results are never mixed across code that changes them). Task keys say
whether the *plan* is the same; this says whether the *training* is: the TD and IQL guidance, and DQL and
EDP in every mode (joint, bc, gfdt, unfreeze, as stacked members of two seeds), IDQL joint, on a toy
dataset in the locomotion and the AntMaze domain (its reward transform and max-Q backup), each artifact
reduced to a sha256 of its tensors. Run it under each commit's code and compare the two files:

    for w in $CAMPAIGN/mid-src .; do (cd $w && PYTHONPATH=$PWD OMP_NUM_THREADS=1 \
        $OLDPWD/.venv/bin/python $OLDPWD/bench/campaign/same_training.py --out /tmp/same-$(basename $w).json); done
    cmp /tmp/same-mid-src.json /tmp/same-..json && echo same training

About a minute of one core. It imports ``modhub`` from ``PYTHONPATH`` (the worktree), so the script itself
can be newer than the commit it checks, as long as the training API it calls (``modhub.training.run``) is
there.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import tempfile
from pathlib import Path
from typing import Any


def digest(path: Path) -> str:
    from modhub.artifacts import read_artifact

    tensors = read_artifact(path).tensors
    h = hashlib.sha256()
    for name in sorted(tensors):
        h.update(name.encode())
        h.update(tensors[name].contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="JSON: run -> digests (plus which modhub ran)")
    args = parser.parse_args()

    import modhub
    from modhub.artifacts import read_artifact, write_artifact
    from modhub.artifacts.codecs import dataset_to_artifact
    from modhub.data.synthetic import toy_dataset
    from modhub.training.run import (
        train_diffusion,
        train_diffusion_members,
        train_guidance,
        train_guidance_members,
    )

    work = Path(tempfile.mkdtemp(prefix="same-training-"))
    tensors, manifest = dataset_to_artifact(toy_dataset(8, obs_dim=3, act_dim=2, max_len=20))
    write_artifact(work / "toy.safetensors", tensors, manifest)
    data = read_artifact(work / "toy.safetensors")
    small: dict[str, Any] = {"hidden": 8, "batch_size": 16, "steps": 6}
    diff = {**small, "diffusion_steps": 3}
    out: dict[str, Any] = {}
    for dom in ("locomotion", "antmaze"):
        td = train_guidance_members(data, algo="td", seeds=[0, 1], domain=dom, out_dir=work / f"td-{dom}", **small)
        out[f"{dom} td members"] = [digest(g.path) for g in td]
        iql = train_guidance(data, algo="iql", seed=0, domain=dom, out_dir=work / f"iql-{dom}", **small)
        out[f"{dom} iql"] = digest(iql.path)
        given = [read_artifact(g.path) for g in td]
        for algo in ("dql", "edp"):
            for mode in ("joint", "bc", "gfdt", "unfreeze"):
                kw: dict[str, Any] = {"guidance": given, "force": True} if mode in ("gfdt", "unfreeze") else {}
                runs = train_diffusion_members(data, algo=algo, mode=mode, seeds=[0, 1], domain=dom,
                                               out_dir=work / f"{algo}-{mode}-{dom}", **kw, **diff)
                out[f"{dom} {algo} {mode} members"] = [[digest(a.path) for a in member] for member in runs]
        idql = train_diffusion(data, algo="idql", mode="joint", seed=0, domain=dom, out_dir=work / f"idql-{dom}",
                               **diff)
        out[f"{dom} idql joint"] = [digest(a.path) for a in idql]
    args.out.write_text(json.dumps(out, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    print(f"{len(out)} runs from {Path(modhub.__file__).parent} -> {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
