# decafsim: every target creates or updates the local .venv by itself.
# The install is stamped, so a second run is fast and quiet when nothing changed.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip --disable-pip-version-check -q
STAMP  := $(VENV)/.decafsim-installed
OUT    ?= decafsim-demo

.PHONY: install test demo bench clean-venv

install: $(STAMP)

# torch is pinned to 2.13.0: on this machine that is the CPU build on disk; any other
# version (or an open range) downloads a multi-GB CUDA build.
$(STAMP): setup.py Makefile
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PIP) install torch==2.13.0 2>&1 | grep -v "is ignored" || true
	@$(PIP) install -e ".[all]" 2>&1 | grep -v "is ignored" || true
	@$(PY) -c "import decafsim, warp, pxr, torch, trimesh, igl, pytetwild, pyvista, matplotlib, isal" \
		|| { echo "decafsim: install incomplete, see the pip output above"; exit 1; }
	@touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q tests

demo: $(STAMP)
	$(VENV)/bin/decafsim demo --out $(OUT)

bench: $(STAMP)
	@$(PIP) install -e ".[all,bench]" 2>&1 | grep -v "is ignored" || true
	$(PY) benchmarks/bench_solver.py --json benchmarks/results/bench_solver_cpu.json

clean-venv:
	rm -rf $(VENV)
