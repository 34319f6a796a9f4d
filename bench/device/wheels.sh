#!/usr/bin/env bash
# Run HERE (the development machine, with the shared venv) before bench/device/run.sh goes to a GPU machine:
# downloads the wheels that machine's Python 3.12 lacks (it has torch, numpy, typer, rich, safetensors, h5py;
# not pydantic) into bench/device/wheels/ (git-ignored). Name that folder in the run's `carry`.
# Versions are the shared venv's, so both machines run the same pydantic.
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-/work/main/.venv/bin/python}
pins=$("$PY" - <<'PY'
from importlib.metadata import version
print(" ".join(f"{n}=={version(n)}" for n in ("pydantic", "pydantic_core", "annotated-types", "typing-inspection",
                                              "typing_extensions")))
PY
)
rm -rf wheels && mkdir wheels
# shellcheck disable=SC2086
"$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    -d wheels $pins
ls -l wheels
