"""Subprocess entry point for :func:`modhub.eval.video.record_video`'s GL-backend fallback.

Run as ``python -m modhub.eval._render_worker STATES.npz OUT.gif ARGS_JSON`` with ``MUJOCO_GL`` set
to the backend to try: a fresh process is the only way to pick another MuJoCo GL backend. The
states file is read with ``allow_pickle=False``; prints one JSON line ``{"frames": N}`` on success.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from modhub.eval.video import render_states, write_gif


def main(argv: list[str]) -> int:
    states_path, out_path, raw_args = argv
    args = json.loads(raw_args)
    with np.load(states_path, allow_pickle=False) as states:
        qpos, qvel = states["qpos"], states["qvel"]
    frames = render_states(args["env_id"], args["env_kwargs"], qpos, qvel, int(args["width"]), int(args["height"]))
    write_gif(frames, Path(out_path), int(args["frame_ms"]))
    print(json.dumps({"frames": len(frames)}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
