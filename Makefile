# dronelib: `make all` re-runs the study, `make test` runs the tests. `make` alone prints help.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# Headless runs write nothing into the home folder.
export MPLCONFIGDIR := $(CURDIR)/build/.config/matplotlib
export IPYTHONDIR := $(CURDIR)/build/.config/ipython
export JUPYTER_CONFIG_DIR := $(CURDIR)/build/.config/jupyter
export JUPYTER_DATA_DIR := $(CURDIR)/build/.config/jupyter-data
export JUPYTER_RUNTIME_DIR := $(CURDIR)/build/.config/jupyter-runtime
export HYPOTHESIS_STORAGE_DIRECTORY := $(CURDIR)/build/.hypothesis
export MPLBACKEND := Agg
export PYTHONHASHSEED := 0

.DEFAULT_GOAL := help
.PHONY: help all smoke test test-browser test-packaging lint bench bench-stacked report lab lock clean

help:  ## print this help
	@echo "dronelib targets:"
	@grep -E '^[a-z-]+:.*## ' $(MAKEFILE_LIST) | sed -E 's/:.*## /\t/' | awk -F'\t' '{printf "  make %-12s %s\n", $$1, $$2}'

# The virtual environment is rebuilt whenever it is missing or older than the lock file.
$(STAMP): environment.lock pyproject.toml
	rm -rf $(VENV)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --no-deps -r environment.lock
	# The working tree itself goes on the path (an editable install without build tools).
	$(PY) -c "import site, pathlib; pathlib.Path(site.getsitepackages()[0], 'dronelib.pth').write_text('$(CURDIR)\\n')"
	touch $(STAMP)

all: $(STAMP)  ## run the whole study (full profile): figures/, results/, docs/ (the notebooks as HTML), README tables
	$(PY) -m dronelib.study run --profile full
	$(MAKE) --no-print-directory bench
	$(PY) -m dronelib.study html
	$(PY) -m dronelib.study report

smoke: $(STAMP)  ## run every notebook with the small smoke profile into build/smoke
	$(PY) -m dronelib.study run --profile smoke

test: $(STAMP) lint  ## ruff, then pytest (includes every notebook in the smoke profile)
	$(PY) -m pytest -n 2 -q

test-browser: $(STAMP)  ## opt-in: the widgets of notebooks 01, 04 and 07 in JupyterLab, driven in headless Chromium (about 3.5 min)
	$(PY) -m pytest -m browser -q

test-packaging: $(STAMP)  ## opt-in: build the wheel, install it into a clean venv, score a policy with its CLI (about 2 min)
	$(PY) -m pytest -m packaging -q

lint: $(STAMP)  ## ruff check and ruff format --check
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

bench: $(STAMP)  ## throughput benchmarks into results/benchmarks.json
	$(PY) benchmarks/env_throughput.py
	$(PY) benchmarks/train_throughput.py
	$(PY) benchmarks/ppo_throughput.py
	$(PY) benchmarks/assignment_timing.py
	$(PY) benchmarks/scaling.py

bench-stacked: $(STAMP)  ## lockstep DQNs vs one at a time (about 10 min; not part of make all)
	$(PY) benchmarks/stacked_dqn.py

report: $(STAMP)  ## regenerate the README reproduction table from results/*.json
	$(PY) -m dronelib.study report

lab: $(STAMP)  ## JupyterLab on the venv with a registered "dronelib" kernel
	$(PY) -m ipykernel install --user --name dronelib --display-name "Python (dronelib)"
	$(VENV)/bin/jupyter lab --notebook-dir=notebooks

# The lock is the whole closure of pyproject.toml's dependencies (with [dev]), resolved by pip
# in a throw-away venv; its header records this command.
lock:  ## re-resolve environment.lock from pyproject.toml
	rm -rf build/lockenv
	$(PYTHON) -m venv build/lockenv
	build/lockenv/bin/python -m pip install --quiet --upgrade pip
	build/lockenv/bin/python -m pip install --quiet '.[dev]'
	{ echo "# environment.lock: every package for Python 3.11, pinned with ==."; \
	  echo "# Generated from pyproject.toml by 'make lock', which runs:"; \
	  echo "#   python3.11 -m venv build/lockenv && build/lockenv/bin/pip install '.[dev]'"; \
	  echo "#   build/lockenv/bin/pip freeze --exclude dronelib --exclude pip"; \
	  echo "# Do not edit by hand."; \
	  build/lockenv/bin/python -m pip freeze --exclude dronelib --exclude pip; } > environment.lock
	rm -rf build/lockenv

clean:  ## remove build/ and the venv (committed figures/ and results/ stay)
	rm -rf build $(VENV) .pytest_cache .ruff_cache
