# semcond — one pinned environment in .venv (Python 3.11). `make setup` is idempotent:
# it reinstalls only when a requirements file changed (stamp file .venv/.setup-stamp).
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.setup-stamp
REQS := requirements/torch.txt requirements/base.txt requirements/constraints.txt setup.py
OUT ?= out
export PIP_DISABLE_PIP_VERSION_CHECK := 1

.PHONY: setup test demo bench clean help

help:
	@echo "make demo   # synthetic scene -> map -> localizer node -> bag replay -> error table"
	@echo "make test   # full test suite (pytest)"
	@echo "make bench  # matching / latency / sfm benchmarks -> benchmarks/results/*.json"

setup: $(STAMP)

$(STAMP): $(REQS)
	@command -v $(PYTHON) >/dev/null || { echo "error: $(PYTHON) not found; install Python 3.11 or run make PYTHON=/path/to/python3.11" >&2; exit 1; }
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -r requirements/torch.txt
	$(PY) -m pip install -q -c requirements/constraints.txt -r requirements/base.txt
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	@touch $(STAMP)

test: setup
	OMP_WAIT_POLICY=$${OMP_WAIT_POLICY:-PASSIVE} $(VENV)/bin/python -m pytest -q test

demo: setup
	OMP_WAIT_POLICY=$${OMP_WAIT_POLICY:-PASSIVE} $(VENV)/bin/semcond demo --out $(OUT)/demo

bench: setup
	$(VENV)/bin/semcond bench matching --json benchmarks/results/matching.json --plot benchmarks/results/matching.png
	$(VENV)/bin/semcond bench latency --json benchmarks/results/latency.json --plot benchmarks/results/latency.png
	$(VENV)/bin/semcond bench pairs --json benchmarks/results/pairs.json
	$(VENV)/bin/semcond bench sfm --json benchmarks/results/sfm.json --plot benchmarks/results/sfm.png
	$(VENV)/bin/semcond bench hostile --json benchmarks/results/hostile.json --plot benchmarks/results/hostile.png

clean:
	rm -rf $(VENV) build install log $(OUT)
