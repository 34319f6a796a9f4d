# The README's two commands: `make demo` (the main job) and `make test` (the suite).
# Both create .venv on first use: torch 2.13.0 (CPU build, from local disk) goes in *before*
# the project, so the project's torch range never pulls a multi-GB CUDA build.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.modhub-installed
export OMP_NUM_THREADS ?= 1
export MODHUB_THREADS ?= 1
export MUJOCO_GL ?= egl
CAMPAIGN ?= /work/campaign

.PHONY: demo test test-slow-ci test-fast lint reference zoo clean-venv

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[gym,plot,postgres,server,dev,ray]"
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/modhub quickstart

# The full suite: SQLite always; PostgreSQL too (installed from Debian's packages if missing,
# started on loopback for the run and stopped afterwards), with headless Chromium for the web pages
# (Debian's chromium + chromium-driver, installed if missing). Then the slow tests CI must still run
# (issue 16): the stage-1 critic's learning test and the shipped behaviour policies' D4RL scores, and
# (issue 13) an imported D4RL-layout AntMaze file trained and scored in the same frame, and the AntMaze
# campaign preset end to end at micro budgets (161 s together on 2 cores; the rest of the slow set takes hours).
SLOW_CI := tests/test_algos_critics.py tests/test_collect.py tests/test_antmaze_make.py tests/test_bench_paper.py \
  -k "stage1_behaviour_critic or score_like_d4rl or imported_d4rl_antmaze or antmaze_preset_at_micro"

test: $(STAMP)
	bash .ci/with-chromium.sh bash .ci/with-postgres.sh $(PY) -m pytest -q
	$(MAKE) test-slow-ci

test-slow-ci: $(STAMP)
	$(PY) -m pytest -q -m slow $(SLOW_CI)

test-fast: $(STAMP)
	$(PY) -m pytest -q -x

# ruff (with pydocstyle's D rules) everywhere; mypy strict on the whole package (pyproject's [tool.mypy]).
lint: $(STAMP)
	$(VENV)/bin/ruff check modhub tests examples bench
	$(PY) -m mypy

reference: $(STAMP)
	$(VENV)/bin/modhub reference --out cli/REFERENCE.md

# The pretrained zoo `make demo` composes: built from the finished paper-mid campaign's hub into
# modhub/assets/zoo/ (bench/zoo/README.md). CAMPAIGN is the folder whose home/ is that hub.
zoo: $(STAMP)
	CAMPAIGN=$(CAMPAIGN) PY=$(PY) bash bench/zoo/build.sh

clean-venv:
	rm -rf $(VENV)
