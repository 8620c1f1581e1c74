# decafsim: every target creates or updates the local .venv by itself.
# The install is stamped, so a second run is fast and quiet when nothing changed.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip --disable-pip-version-check -q
STAMP  := $(VENV)/.decafsim-installed
OUT    ?= decafsim-demo

.PHONY: install test test-fresh demo bench clean-venv

install: $(STAMP)

# torch is pinned to 2.13.0: on this machine that is the CPU build on disk; any other
# version (or an open range) downloads a multi-GB CUDA build.
$(STAMP): setup.py Makefile
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@$(PIP) install torch==2.13.0 2>&1 | grep -v "is ignored" || true
	@$(PIP) install -e ".[all]" 2>&1 | grep -v "is ignored" || true
	@$(PY) -c "import decafsim, warp, pxr, torch, trimesh, igl, pytetwild, pyvista, matplotlib, isal, viser, playwright, av, importlib.util as u; assert u.find_spec('omni.asset_validator')" \
		|| { echo "decafsim: install incomplete, see the pip output above"; exit 1; }
	@touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q tests

# `decafsim view`'s browser tests drive Debian's chromium through playwright (never playwright's own
# browser downloads): installed from apt when missing, quiet when it is there.
.PHONY: browser
install test: browser
browser:
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || { \
	if command -v apt-get >/dev/null 2>&1; then \
		sudo=$$([ "$$(id -u)" = 0 ] || echo sudo); echo "decafsim: installing Debian's chromium for the view tests"; \
		{ $$sudo apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$sudo apt-get install -y -qq chromium >/dev/null; } \
			|| { echo "decafsim: could not install chromium; run: sudo apt-get install -y chromium"; exit 1; }; \
	else echo "decafsim: the view tests need Chromium: install your system's chromium package (Debian: apt-get install -y chromium)"; fi; }

# What CI and a new user see: a fresh clone of HEAD (committed work only) in a temporary folder, its own .venv,
# empty decafsim and Warp kernel caches, then `make test` there. pip's download cache is kept (it only saves
# downloads). `make test-fresh` prints the folder it used; it is removed when the run passes.
test-fresh:
	@set -e; tmp=$$(mktemp -d -t decafsim-fresh-XXXXXX); echo "decafsim: fresh clone in $$tmp"; \
	git clone -q "$(CURDIR)" "$$tmp/decafsim"; mkdir -p "$$tmp/cache/decafsim" "$$tmp/cache/warp"; \
	cd "$$tmp/decafsim" && DECAFSIM_CACHE="$$tmp/cache/decafsim" WARP_CACHE_PATH="$$tmp/cache/warp" \
		$(MAKE) --no-print-directory test PYTHON=$(PYTHON); \
	rm -rf "$$tmp"

demo: $(STAMP)
	$(VENV)/bin/decafsim demo --out $(OUT)

bench: $(STAMP)
	@$(PIP) install -e ".[all,bench]" 2>&1 | grep -v "is ignored" || true
	$(PY) benchmarks/tables.py --record $(PY) benchmarks/bench_solver.py --device cpu --scenes 1 --json benchmarks/results/bench_solver_cpu.json

clean-venv:
	rm -rf $(VENV)
