# The two commands of the README: `make reproduce` and `make test`.
# Both create .venv and install the project into it when it is missing or stale.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PRESET ?= small
# Which PyTorch build `make install` puts in, at the lock's torch version: `cpu` or a CUDA tag such as
# cu126 / cu128. Default: a CUDA build where an NVIDIA driver answers (`nvidia-smi -L`), else cpu.
# A CUDA build always comes from PyTorch's own wheel index; the CPU build comes from the lock's
# `+cpu` pin as pip finds it (this machine's local wheels), or from PyTorch's CPU index with
# TORCH_FROM_INDEX=1 (a machine with only the public index: PyPI has no `+cpu` builds).
TORCH ?= $(if $(shell nvidia-smi -L 2>/dev/null),cu126,cpu)
TORCH_FROM_INDEX ?= $(if $(filter cpu,$(TORCH)),,1)
TORCH_VERSION := $(shell sed -n 's/^torch==\([0-9.]*\).*/\1/p' requirements.lock)
TORCH_INDEX := https://download.pytorch.org/whl/$(TORCH)
# User values reach the commands through the environment ("$$PRESET"), never pasted into the shell
# line: a path with spaces, quotes or ';' stays one argument, and no value runs as a command.
export PRESET DRY_RUN COMPARE_ONLY KEEP JOBS

# Keep Jupyter/matplotlib state inside the repo (no writes to $HOME).
export JUPYTER_DATA_DIR := $(CURDIR)/.jupyter/data
export JUPYTER_RUNTIME_DIR := $(CURDIR)/.jupyter/runtime
export JUPYTER_CONFIG_DIR := $(CURDIR)/.jupyter/config
export IPYTHONDIR := $(CURDIR)/.jupyter/ipython
export MPLCONFIGDIR := $(CURDIR)/.jupyter/mpl
export MUJOCO_GL ?= egl
export CMTOUCH_CACHE ?= $(CURDIR)/.cache
$(shell mkdir -p .jupyter/data .jupyter/runtime .jupyter/config .jupyter/ipython .jupyter/mpl)

.PHONY: install lint test test-fast reproduce lab lab-check record lock bench policy clean

install: $(STAMP)

$(STAMP): pyproject.toml requirements.lock jupyter/overrides.json $(VENV)/.torch-$(TORCH)
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
ifeq ($(TORCH_FROM_INDEX),)
	$(PY) -m pip install --quiet -r requirements.lock
else
	@# torch first, from PyTorch's index; then the rest of the lock without its torch pin.
	$(PY) -m pip install --quiet --index-url $(TORCH_INDEX) "torch==$(TORCH_VERSION)+$(TORCH)"
	grep -v '^torch==' requirements.lock > $(VENV)/requirements-$(TORCH).txt
	$(PY) -m pip install --quiet -r $(VENV)/requirements-$(TORCH).txt
endif
ifneq ($(TORCH),cpu)
	$(PY) -c "import torch; assert torch.version.cuda, 'installed torch has no CUDA'; print('torch', torch.__version__, 'CUDA', torch.version.cuda)"
endif
	$(PY) -m pip install --quiet --no-deps -e .
	$(PY) -m ipykernel install --sys-prefix --name cmtouch --display-name "Python (cmtouch)"
	@# The project's JupyterLab defaults (no "Jupyter news?" pop-up, no update check): lab/settings/overrides.json.
	mkdir -p $(VENV)/share/jupyter/lab/settings && cp jupyter/overrides.json $(VENV)/share/jupyter/lab/settings/
	@touch $(STAMP)

# A venv remembers which torch build it holds: asking for another reinstalls.
$(VENV)/.torch-$(TORCH):
	@mkdir -p $(VENV) && rm -f $(VENV)/.torch-* && touch $@

# ruff (lint + import order; config in pyproject.toml) on the code and tests, mypy on the package.
lint: install
	$(VENV)/bin/ruff check cmtouch tests benchmarks
	$(VENV)/bin/mypy

# Lint, then the unit tests, the full object/pose sweep, the notebook checks: TEST_JOBS test processes side by
# side (pytest-xdist; a file's tests stay in one process, so its module fixtures are built once).
TEST_JOBS ?= auto
test: lint
	$(PY) -m pytest -n $(TEST_JOBS) --dist loadfile

# Under a minute: everything but the tests marked slow (the sweeps, the pipeline, the notebooks, the browser).
test-fast: install
	$(PY) -m pytest -m "not slow"

# DRY_RUN=1: list each stage as cached or 'would run: <why>' without starting a kernel.
# JOBS=N: cores for stages that run side by side (default: all; JOBS=1 runs one stage at a time).
reproduce: install
	$(PY) -m cmtouch.pipeline --preset "$$PRESET" $$(case "$$DRY_RUN" in (1|yes|true) echo --dry-run;; esac) \
	  $${JOBS:+--jobs "$$JOBS"}

# Rerun PRESET into a temporary directory and compare its tables with the committed figures/$(PRESET)/
# (tolerances: cmtouch/report/verify.py); exit 1 on a mismatch. COMPARE_ONLY=DIR compares an existing rerun;
# KEEP=1 keeps the rerun's directory on success too (it is always kept on a mismatch).
.PHONY: verify
verify: install
	$(PY) -m cmtouch.report.verify --preset "$$PRESET" $${COMPARE_ONLY:+--compare-only "$$COMPARE_ONLY"} \
	  $$(case "$$KEEP" in (1|yes|true) echo --keep;; esac)

# JupyterLab on notebooks/ (the kernel runs there; the notebooks resolve every path against the repo root).
lab: install
	$(VENV)/bin/jupyter lab --notebook-dir=notebooks

# The notebooks as a person sees them: JupyterLab serves an executed notebook,
# headless Chromium renders it, every image must be there (needs `chromium`).
lab-check: install
	CMTOUCH_REQUIRE_CHROMIUM=1 $(PY) -m pytest -q tests/test_lab_browser.py

# Copy runs/$(PRESET)/*.ipynb (executed) into figures/$(PRESET)/notebooks/, the committed record.
record: install
	$(PY) -m cmtouch.report.notebook_record --preset "$$PRESET"

# docs/performance.md (+ .csv): each stage's rate against a limit measured in the same run
# (QUICK=1: the short version, < 3 min on 2 busy cores; RUNS=DIR: whose stage records to show).
bench: install
	$(PY) benchmarks/performance.py $$(case "$$QUICK" in (1|yes|true) echo --quick;; esac) \
	  $${RUNS:+--runs "$$RUNS"}
	$(PY) benchmarks/sim_throughput.py
	$(PY) benchmarks/collect_throughput.py --quick
	$(PY) benchmarks/train_throughput.py --quick

# Retrain the blind MPO exploration agent (resumes; writes policies/mpo_props.*).
policy: install
	$(PY) -m cmtouch.collect.train_policy --steps 50000 --seed 0 --out policies --run-dir runs/mpo

# Re-pin requirements.lock from a fresh resolve of pyproject.toml (the runtime and the dev extra).
lock:
	rm -rf /tmp/cmtouch-lock && $(PYTHON) -m venv /tmp/cmtouch-lock
	/tmp/cmtouch-lock/bin/pip install --quiet torch==2.13.0 -e '.[dev]'
	/tmp/cmtouch-lock/bin/pip freeze --exclude-editable | grep -v '^cmtouch' > requirements.lock

clean:
	rm -rf $(VENV) .jupyter .pytest_cache .mypy_cache .ruff_cache
