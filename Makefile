# edgevio top-level Makefile. `make demo` and `make test` each set up everything they need.
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
PIP     = $(PY) -m pip
EDGEVIO = $(VENV)/bin/edgevio
STAMP   = $(VENV)/.installed
DEMO   ?= build/demo

.PHONY: setup test test-quick demo bench firmware clean

setup: $(STAMP)

# The constraints file pins torch to the CPU build on this machine's disk.
$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet -c constraints.txt -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

test-quick: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

demo: $(STAMP)
	$(PY) -m edgevio.demo $(DEMO)

bench: $(STAMP)
	$(PY) -m bench.run

clean:
	rm -rf build .pytest_cache
