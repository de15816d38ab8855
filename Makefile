# The documented entry points. `make demo` and `make test` set everything up on a fresh machine.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMP := $(VENV)/.stamp-setup
EXTRAS ?= maptile,data,model,view,dev
# torch is installed first and on its own, pinned, so that no other requirement can pull a CUDA build.
# On a machine whose default index serves CUDA wheels, point TORCH_INDEX at a CPU wheel index.
TORCH_SPEC ?= torch==2.13.0
TORCH_INDEX ?=

.PHONY: setup demo test test-fast lint format stubs bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade "pip>=24"
	$(PIP) install --quiet $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX)) "$(TORCH_SPEC)"
	$(PIP) install --quiet -c constraints.txt -e ".[$(EXTRAS)]"
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/priormap demo

test: $(STAMP)
	$(PY) -m pytest -q

test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy core services clients apps
	$(VENV)/bin/lint-imports
	$(PY) scripts/check_sizes.py

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

# Regenerate the protobuf/gRPC stubs with the pinned grpcio-tools; tests fail when the committed ones are stale.
stubs: $(STAMP)
	$(PY) -m priormap.protogen

bench: $(STAMP)
	$(VENV)/bin/priormap bench maptile

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache
