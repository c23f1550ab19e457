# Two commands on a fresh machine: `make demo` and `make test`. Each sets itself up.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test test-slow bench clean sysdeps

sysdeps:
	@./.ci/sysdeps.sh

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory sysdeps
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# CPU build of torch first, so no dependency pulls the multi-GB CUDA build
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test]'
	-$(BIN)/pip install -q evo
	# compile the numba kernels (fusion, depth registration, OBJ text) once, into their cache (else the first run does it)
	$(BIN)/python -c 'from lowlight_mapper.fuse import kernels as f; from lowlight_mapper.io import kernels as i; f.warm(); i.warm(); from lowlight_mapper.export import objtext as o; o.warm(); from lowlight_mapper.track import kernels as t; t.warm()'
	@touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/lowlight-mapper demo --out runs/demo

test: $(STAMP)
	$(BIN)/python -m pytest -q -x --durations=15

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

bench: $(STAMP)
	$(BIN)/lowlight-mapper bench all --out bench_results

clean:
	rm -rf runs bench_results .pytest_cache
