# Bootstraps .venv idempotently: torch 2.13.0 first, then the project. On our build machines pip
# finds torch's CPU wheel on disk; elsewhere TORCH_INDEX=https://download.pytorch.org/whl/cpu takes
# the CPU build from PyTorch's index instead of the default index's CUDA build (several GB).
PY ?= python3
TORCH_INDEX ?=
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test demo venv bench lint clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	@$(PY) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "make: $(PY) is Python %d.%d, the project needs 3.11 or newer: make PY=python3.11 ..." % sys.version_info[:2])'
	@if [ -e $(VENV) ] && ! $(BIN)/python -c 'import sys, pip; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then \
	  echo "make: $(VENV) has no pip or a Python older than 3.11 (a failed first run?): making it again"; rm -rf $(VENV); fi
	@test -x $(BIN)/python || $(PY) -m venv $(VENV) || { rm -rf $(VENV); \
	  echo "make: '$(PY) -m venv' failed (Debian/Ubuntu: apt-get install python3-venv)" >&2; exit 1; }
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0 $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(BIN)/python -m pip install -q -e '.[dev,export]'
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest -q

demo: $(STAMP)
	$(BIN)/cabbage demo

bench: $(STAMP)
	$(BIN)/python -m pytest -q -m bench

lint: $(STAMP)
	$(BIN)/ruff check shared services tests

clean:
	rm -rf $(VENV)
