"""Real processes: concurrent pushes to one name, and a crash between blob write and row insert."""
# ruff: noqa: F811  (pytest fixtures imported from hubfixtures are redefined as arguments)

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from hubfixtures import db_url, hub, pg_db_url, toy  # noqa: F401

from modhub.hub import Hub
from modhub.registry.blobs import CRASHPOINT_ENV

WORKERS = 8
PUSHES = 2

# Each worker waits for the go-file, then pushes PUSHES distinct artifacts to the same name.
WORKER = r"""
import os, sys, time
from pathlib import Path
import numpy as np
from modhub.artifacts import Manifest
from modhub.hub import Hub
worker, go = int(sys.argv[1]), Path(sys.argv[2])
hub = Hub()
hub.ls()  # open and schema-check before the race starts
while not go.exists():
    time.sleep(0.005)
for i in range(int(sys.argv[3])):
    t = {"w": np.full(4, worker * 100 + i, np.float32)}
    v = hub.push("guidance", "shared", (t, Manifest(kind="guidance", seed=worker * 100 + i)))
    print(v.version, v.sha256, flush=True)
hub.close()
"""


def _env(home: Path, db_url: str | None) -> dict[str, str]:
    env = dict(os.environ, MODHUB_HOME=str(home), MODHUB_THREADS="1", OMP_NUM_THREADS="1")
    env.pop("MODHUB_DB_URL", None)
    if db_url:
        env["MODHUB_DB_URL"] = db_url
    return env


def test_concurrent_pushes_get_distinct_contiguous_versions(hub: Hub, db_url: str | None,
                                                            _isolated_home: Path, tmp_path: Path) -> None:
    hub.ls()  # create the schema once, as `modhub db upgrade` would
    go = tmp_path / "go"
    env = _env(_isolated_home, db_url)
    procs = [subprocess.Popen([sys.executable, "-c", WORKER, str(w), str(go), str(PUSHES)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for w in range(WORKERS)]
    time.sleep(0.5)
    go.touch()
    outputs = [p.communicate(timeout=300) for p in procs]
    for p, (_, err) in zip(procs, outputs, strict=True):
        assert p.returncode == 0, err
        assert "locked" not in err.lower() and "error" not in err.lower(), err
    claimed = [int(x) for out, _ in outputs for x in out.split()[0::2]]
    assert sorted(claimed) == list(range(1, WORKERS * PUSHES + 1))
    stored = hub.ls("guidance", name="shared")
    assert [v.version for v in stored] == list(range(1, WORKERS * PUSHES + 1))
    assert len({v.sha256 for v in stored}) == WORKERS * PUSHES  # nothing lost, nothing merged
    assert hub.verify().ok


CRASHER = r"""
import numpy as np
from modhub.artifacts import Manifest
from modhub.hub import Hub
Hub().push("guidance", "crashy", ({"w": np.ones(8, np.float32)}, Manifest(kind="guidance", seed=1)))
print("survived")
"""


def test_crash_between_blob_and_row_leaves_nothing_dangling(hub: Hub, db_url: str | None,
                                                           _isolated_home: Path) -> None:
    hub.push("guidance", "keep", toy(seed=1))
    for point in ("blob-written", "before-row"):
        env = dict(_env(_isolated_home, db_url), **{CRASHPOINT_ENV: point})
        proc = subprocess.run([sys.executable, "-c", CRASHER], env=env, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 137 and "survived" not in proc.stdout, proc.stderr
    assert [v.name for v in hub.ls()] == ["keep"]  # no row for the crashed push
    report = hub.verify()
    assert report.ok and report.dangling == ()
    assert len(report.orphans) == 1 and len(report.stale_tmp) == 1  # one blob renamed, one temp file left
    assert hub.gc(grace_s=3600).removed_blobs == ()  # young files are protected (a push may be in flight)
    cleaned = hub.gc(grace_s=0)
    assert len(cleaned.removed_blobs) == 1 and len(cleaned.removed_tmp) == 1
    after = hub.verify()
    assert after.ok and after.orphans == () and after.stale_tmp == ()
    assert hub.load("keep").manifest.seed is None
    # The same push, uninterrupted, now succeeds normally.
    proc = subprocess.run([sys.executable, "-c", CRASHER], env=_env(_isolated_home, db_url), capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0 and "survived" in proc.stdout, proc.stderr
    assert hub.resolve("crashy").version == 1


DATASET_CRASHER = r"""
from modhub.data.synthetic import toy_dataset
from modhub.hub import Hub
Hub().add_dataset(toy_dataset(5, seed=4), "toy")
print("survived")
"""


def test_crash_inside_a_multi_version_write_leaves_no_row(hub: Hub, db_url: str | None, _isolated_home: Path) -> None:
    """A process killed after the dataset row, before the commit, leaves neither the dataset nor its normstats."""
    env = dict(_env(_isolated_home, db_url), **{CRASHPOINT_ENV: "after-row"})
    proc = subprocess.run([sys.executable, "-c", DATASET_CRASHER], env=env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 137 and "survived" not in proc.stdout, proc.stderr
    assert hub.ls() == []
    proc = subprocess.run([sys.executable, "-c", DATASET_CRASHER], env=_env(_isolated_home, db_url),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and "survived" in proc.stdout, proc.stderr
    assert [v.ref for v in hub.ls()] == ["dataset/toy:v1", "normstats/toy-zscore:v1"]
