# Two entry points, each sets itself up: `make demo` and `make test`.
# The venv gets the local CPU build of torch first (torch==2.13.0); the
# package's own `torch>=2.2` is then already satisfied and pulls nothing more.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.lego-installed
TORCH ?= torch==2.13.0
export PYTHONHASHSEED := 0

.PHONY: setup demo test unit notebooks data clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet "$(TORCH)"
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $@

demo: $(STAMP)
	$(BIN)/lego demo --out demo_out

# Unit tests and every notebook under nbval, in one pytest run.
test: $(STAMP)
	$(BIN)/python -m pytest -q tests notebooks --nbval-lax --nbval-current-env \
		--nbval-sanitize-with tests/nbval_sanitize.cfg

unit: $(STAMP)
	$(BIN)/python -m pytest -q tests

notebooks: $(STAMP)
	$(BIN)/python -m pytest -q notebooks --nbval-lax --nbval-current-env \
		--nbval-sanitize-with tests/nbval_sanitize.cfg

# Regenerate data/synthetic/ (the shipped files must not change).
data: $(STAMP)
	$(BIN)/lego build-data

clean:
	rm -rf $(VENV) demo_out
