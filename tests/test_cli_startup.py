"""Registry commands start without torch: listing or moving artifacts must not pay for a deep-learning stack.

Each command runs in a fresh interpreter (``python -m modhub``) on a seeded hub, and the test reads
back which heavy modules that interpreter imported. Torch alone costs over a second and ~300 MB at
start-up; ``ls`` / ``show`` and the other bookkeeping commands need none of it, so they are checked
to import none of it (``compat show`` of a *stored* report included: only computing one needs torch; ``zoo ls``
and ``zoo pull`` too: a zoo is JSON and an export bundle).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from composefixtures import diffusion_source, guidance_source, toy
from zoofixtures import TinyZoo

from modhub.hub import Hub

ROOT = Path(__file__).resolve().parent.parent
HEAVY = ("torch", "safetensors.torch", "h5py", "gymnasium", "mujoco", "matplotlib")
# One interpreter runs the commands in order and records, after each, the heavy modules loaded so
# far: modules accumulate, so the first command whose list is not empty is the one that imported.
_RUN = """
import json, sys
from modhub.cli import main
out = []
for args in json.loads(sys.argv[1]):
    sys.argv = ["modhub", *args]
    try:
        main()
        code = 0
    except SystemExit as exc:
        code = exc.code or 0
    out.append([code, [m for m in HEAVY if m in sys.modules]])
print("RESULT=" + json.dumps(out), file=sys.stderr)
"""


def _modhub(*commands: tuple[str, ...]) -> list[tuple[int, list[str]]]:
    """Run each ``modhub ARGS`` in one fresh interpreter from the repo root: (exit code, heavy modules so far)."""
    script = f"HEAVY = {list(HEAVY)!r}\n" + _RUN
    proc = subprocess.run([sys.executable, "-c", script, json.dumps(commands)], cwd=ROOT,
                          env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True, timeout=300)
    marker = [ln for ln in proc.stderr.splitlines() if ln.startswith("RESULT=")]
    assert proc.returncode == 0 and marker, proc.stderr[-3000:]
    return [(code, heavy) for code, heavy in json.loads(marker[-1][len("RESULT="):])]


@pytest.fixture(scope="module")
def seeded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A hub with a guidance, a diffusion model, an alias and a stored compatibility report."""
    root = tmp_path_factory.mktemp("startup") / "hub"
    data = toy(seed=0)
    with Hub(home=root) as h:
        h.push("diffusion", "dql", diffusion_source(data))
        h.push("guidance", "iql", guidance_source(data))
        h.compat("iql", "dql")  # stored: `compat show iql dql` below only reads it
    return root


def test_registry_commands_never_import_torch(seeded: Path, tmp_path: Path, tiny_zoo: TinyZoo) -> None:
    home = ("--home", str(seeded))
    zoo = ("--zoo", str(tiny_zoo.zoo))
    bundle, pulled = tmp_path / "b.tar", tmp_path / "iql.safetensors"
    commands: list[tuple[str, ...]] = [
        ("ls", *home), ("ls", "guidance", "--json", *home), ("show", "iql", *home), ("show", "dql", "--json", *home),
        ("lineage", "iql", *home), ("alias", "set", "iql", "best", *home), ("pull", "iql@best", "--out", str(pulled),
                                                                            *home),
        ("push", "guidance", "copy", str(pulled), *home), ("verify", "--all", *home), ("gc", "--dry-run", *home),
        ("export", "iql", "dql", "--out", str(bundle), *home), ("import", str(bundle), "--home", str(tmp_path / "h2")),
        ("compat", "ls", *home), ("compat", "show", "iql", "dql", "--json", *home),
        ("compat", "show", "iql", "dql", *home),
        ("zoo", "ls", *zoo), ("zoo", "ls", "--json", *zoo), ("zoo", "pull", "tiny-joint", *zoo, "--home",
                                                             str(tmp_path / "h3")),
    ]
    for args, (code, heavy) in zip(commands, _modhub(*commands), strict=True):
        assert code == 0, args
        assert heavy == [], f"`modhub {' '.join(args[:3])}` imported {heavy}"


def test_the_check_sees_torch_when_a_command_needs_it(seeded: Path) -> None:
    # the same harness on a command that computes (a report not yet stored, in select mode): torch is seen
    ((code, heavy),) = _modhub(("compat", "show", "iql", "dql", "--mode", "select", "--json", "--home", str(seeded)))
    assert code == 0 and "torch" in heavy
