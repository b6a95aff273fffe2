# The two commands: `make demo` and `make test`. Each bootstraps .venv on its own.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

.PHONY: demo test bench setup clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e ".[dev]"
	$(BIN)/rerun analytics disable >/dev/null 2>&1 || true
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/teleop demo

test: $(STAMP)
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/teleop bench ik

clean:
	rm -rf $(VENV) logs
