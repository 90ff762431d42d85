# Every target sets up .venv on a fresh machine: torch==2.13.0 first (a plain `torch`
# pulls a multi-GB CUDA build), then the project with its dev extras.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
JOBS ?= 2
OUT ?= runs

.PHONY: install test test-slow demo bench clean

install: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e ".[dev]"
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -n $(JOBS) tests
	$(PY) -m pytest -q -p no:cacheprovider --doctest-modules torchrl_tmpo

test-slow: $(STAMP)
	$(PY) -m pytest -q -n $(JOBS) -m slow tests

demo: $(STAMP)
	$(PY) examples/wall_detour.py --out $(OUT)/wall_detour

bench: $(STAMP)
	$(PY) benchmarks/bench_loss.py
	$(PY) benchmarks/bench_tree.py
	$(PY) benchmarks/bench_grouped.py

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .hypothesis
