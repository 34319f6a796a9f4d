"""Trajectory pictures and goal-reaching rates of the AntMaze datasets in a hub (issue 13's data check).

`modhub data make antmaze-*` registers a dataset; this draws what it holds (the torso's path over the
maze's walls, green where the episode reached its goal) and writes the numbers beside it, naming the
hub ref and content digest, so the committed picture is of the exact data the campaign trains on:

    python bench/behaviour/antmaze_pictures.py antmaze-umaze antmaze-umaze-diverse --home /work/campaign/home
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from modhub.behaviour.antmaze import picture
from modhub.behaviour.collect import BENCH_DIR
from modhub.hub import Hub


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("names", nargs="+", help="dataset names in the hub (antmaze-umaze, ...)")
    parser.add_argument("--home", default=None, help="the hub (default: MODHUB_HOME or ~/.modhub)")
    parser.add_argument("--out", type=Path, default=BENCH_DIR, help="folder for NAME.png and NAME.json")
    args = parser.parse_args(argv)
    hub = Hub(args.home)
    for name in args.names:
        version = hub.resolve(f"dataset/{name}")
        ds = hub.load_dataset(name)
        summary = picture(ds, args.out / f"{name}.png", ref=version.ref, digest=version.manifest.dataset_digest)
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
