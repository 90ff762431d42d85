# Every target sets up .venv on a fresh machine: torch first (a plain `torch` lets the
# resolver pull a multi-GB CUDA build), then the project with its dev extras.
#   TORCH_SPEC       the torch requirement (default torch==2.13.0)
#   TORCH_INDEX_URL  the index to take it from, e.g. https://download.pytorch.org/whl/cpu
#                    (empty: pip's configured indexes; on a stock machine that is PyPI's CUDA build)
#   USE_INSTALLED_TORCH=1  build .venv with --system-site-packages and use the torch already
#                    installed for $(PYTHON) instead of installing one
PYTHON ?= python3
TORCH_SPEC ?= torch==2.13.0
TORCH_INDEX_URL ?=
USE_INSTALLED_TORCH ?= 0
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
JOBS ?= 2
OUT ?= runs

.PHONY: install test test-slow demo bench clean

install: $(STAMP)

ifeq ($(USE_INSTALLED_TORCH),1)
VENV_FLAGS := --system-site-packages
INSTALL_TORCH := $(PY) -c "import torch; print('using the installed torch', torch.__version__)"
else
VENV_FLAGS :=
INSTALL_TORCH := $(PY) -m pip install -q "$(TORCH_SPEC)" $(if $(TORCH_INDEX_URL),--index-url $(TORCH_INDEX_URL))
endif

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV_FLAGS) $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(INSTALL_TORCH)
	$(PY) -m pip install -q -e ".[dev]"
	touch $(STAMP)

# One parallel run: the tests and the library's docstring examples share the workers. Tests are handed
# out one at a time, longest modules first (tests/conftest.py), so the workers finish together; tests
# marked with one xdist_group share a worker (and their module-scoped fixtures).
XDIST := -n $(JOBS) --dist loadgroup --no-loadscope-reorder

test: $(STAMP)
	$(PY) -m pytest -q $(XDIST) --doctest-modules tests torchrl_tmpo

test-slow: $(STAMP)
	$(PY) -m pytest -q $(XDIST) -m slow tests

demo: $(STAMP)
	$(PY) examples/wall_detour.py --out $(OUT)/wall_detour

bench: $(STAMP)
	$(PY) benchmarks/bench_loss.py
	$(PY) benchmarks/bench_loss_stages.py
	$(PY) benchmarks/bench_tree.py
	$(PY) benchmarks/bench_grouped.py

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .hypothesis
