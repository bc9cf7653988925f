# lunarsim: `make test` and `make demo` set everything up on a fresh Debian/Ubuntu machine.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.lunarsim-installed

.PHONY: test setup lint clean demo

setup: $(STAMP)

$(STAMP): pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	# Check that drjit will get a libLLVM >= 17 (the wheel's, else the system's).
	$(BIN)/lunarsim doctor --require-llvm
	# Headless Chromium for the report's browser test (skipped without it); only as root.
	-command -v chromium >/dev/null || (command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ] && (apt-get install -y --no-install-recommends chromium || (apt-get update -qq && apt-get install -y --no-install-recommends chromium))) || true
	touch $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

clean:
	rm -rf $(VENV) build dist *.egg-info

demo: $(STAMP)
	$(BIN)/lunarsim demo -o demo-output
