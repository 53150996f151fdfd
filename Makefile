# kinelab: `make demo` and `make test` each set up .venv when needed and run.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
STAMP  := $(VENV)/.kinelab-installed

.PHONY: demo test install clean

demo: $(STAMP)
	$(VENV)/bin/lab demo

test: $(STAMP)
	$(PY) -m pytest

install: $(STAMP)

# torch is pinned (constraints.txt) to the 2.13.0 CPU wheel: no CUDA downloads.
$(STAMP): pyproject.toml constraints.txt
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "kinelab needs Python >= 3.11; set PYTHON=python3.11")'
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet -c constraints.txt "torch==2.13.0"
	$(PIP) install --quiet -c constraints.txt -e ".[dev]"
	@touch $(STAMP)

clean:
	rm -rf $(VENV) demo-output .pytest_cache
