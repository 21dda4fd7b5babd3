# Two entry points, each sets itself up: `make demo` and `make test`.
# torch comes first, pinned, so the package's own `torch>=2.2` is already
# satisfied and pulls nothing more. The default stack is torch 2.14.1 with
# torchvision 0.29.1 because open_clip (real CLIP, tested in CI) imports
# torchvision, and PyPI's torchvision does not import beside the CPU-only
# torch 2.13.0. Without CLIP: `make TORCH=torch==2.13.0 EXTRAS=test`, and
# `LEGO_SKIP_CLIP=1` for the tests.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.lego-installed
TORCH ?= torch==2.14.1 torchvision==0.29.1
EXTRAS ?= test,clip
export PYTHONHASHSEED := 0

.PHONY: setup demo test unit notebooks data clean

setup: $(STAMP)

$(STAMP): pyproject.toml Makefile
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet $(TORCH)
	$(BIN)/python -m pip install --quiet -e ".[$(EXTRAS)]"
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

# Regenerate data/synthetic/ (equal to the shipped files to 1e-6 m; --force: it replaces them).
data: $(STAMP)
	$(BIN)/lego build-data --force

clean:
	rm -rf $(VENV) demo_out
