# Two entry points, each sets itself up: `make demo` and `make test`.
# torch comes first, pinned, so the package's own `torch>=2.2` is already
# satisfied and pulls nothing more. The default stack is the CPU-only torch 2.13.0
# (about 1.7 GB in .venv with everything the course needs). Real CLIP is an extra
# with a stack of its own, in .venv-clip (`make clip-test`, about 6 GB): open_clip
# imports torchvision, and PyPI's torchvision only imports beside torch 2.14.1 with
# torchvision 0.29.1, CUDA builds that also run on the CPU.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.lego-installed
TORCH ?= torch==2.13.0
EXTRAS ?= test,lab,photo
CLIP_VENV ?= .venv-clip
CLIP_TORCH ?= torch==2.14.1 torchvision==0.29.1
export PYTHONHASHSEED := 0

.PHONY: setup demo test clip-test unit notebooks data ict-data clean lab browser-test rig-clients lint site

setup: $(STAMP)

$(STAMP): pyproject.toml Makefile
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet $(TORCH)
	$(BIN)/python -m pip install --quiet -e ".[$(EXTRAS)]"
	touch $@

demo: $(STAMP)
	$(BIN)/lego demo --out demo_out

# The course in JupyterLab, from the repository root (open notebooks/ in the file browser).
# ipykernel >= 7.3 warns "Kernel is running over TCP without encryption" at every kernel start
# unless the server hands it CurveZMQ keys; transport_encryption=auto does that whenever
# the kernelspec supports it. pyzmq without libsodium cannot, and "auto" would then refuse
# to start kernels, so the flag is only passed where zmq.has("curve").
# (make test / make notebooks print nothing: nbval sends the kernel's stderr to /dev/null.)
LAB_CURVE = $$($(BIN)/python -c 'import zmq; print("--MappingKernelManager.transport_encryption=auto" if zmq.has("curve") else "")')

lab: $(STAMP)
	$(BIN)/jupyter lab --notebook-dir=. $(LAB_CURVE) $$( [ "$$(id -u)" = 0 ] && echo --allow-root )

# The style studio driven in headless Chromium (tests/browser). Installs Debian's
# chromium and chromium-driver with apt-get when run as root and they are missing;
# otherwise the test says it was skipped and why.
browser-test: $(STAMP)
	@if ! command -v chromium >/dev/null || ! command -v chromedriver >/dev/null; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver \
	      || echo "browser-test: apt-get could not install chromium; the test will be skipped"; \
	  else echo "browser-test: chromium/chromedriver missing and not root; the test will be skipped"; fi; \
	fi
	$(BIN)/python -m pytest -q -rs tests/browser

# The rig of `lego export-rig` in the clients animators open it with (tests/test_rig_clients.py):
# the Khronos glTF validator, from npm into .tools/ (git ignores it), and Debian's Blender 3.4
# (with python3-numpy, which its glTF importer needs). As root, apt-get installs whichever of
# blender and npm is missing; a tool that is still missing makes its tests say they were skipped and why.
GLTF_VALIDATOR ?= gltf-validator@2.0.0-dev.3.10
rig-clients: $(STAMP)
	@missing=""; command -v blender >/dev/null || missing="blender python3-numpy"; \
	command -v npm >/dev/null || missing="$$missing nodejs npm"; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing \
	      || echo "rig-clients: apt-get could not install $$missing; their tests will be skipped"; \
	  else echo "rig-clients: $$missing missing and not root; their tests will be skipped"; fi; \
	fi
	@if [ ! -f .tools/node_modules/gltf-validator/package.json ] && command -v npm >/dev/null; then \
	  npm install --prefix .tools --no-audit --no-fund --silent $(GLTF_VALIDATOR) \
	    || echo "rig-clients: npm could not install $(GLTF_VALIDATOR); its test will be skipped"; \
	fi
	$(BIN)/python -m pytest -q -rs -s tests/test_rig_clients.py

# pyflakes and import order (ruff, pinned in the test extra; settings in pyproject.toml).
lint: $(STAMP)
	$(BIN)/ruff check lego tests benchmarks docs

# The linter, then unit tests and every notebook under nbval in one pytest run; then a check
# that the run changed no tracked file (tests work on copies; a user's own edits are recorded first).
test: $(STAMP)
	$(BIN)/ruff check lego tests benchmarks docs
	$(BIN)/python tests/tracked_files.py snapshot $(VENV)/.tracked-before-test
	$(BIN)/python -m pytest -q -rs tests notebooks --nbval --nbval-current-env \
		--nbval-sanitize-with tests/nbval_sanitize.cfg
	$(BIN)/python tests/tracked_files.py check $(VENV)/.tracked-before-test

# The tests of real CLIP (marked `clip`: every test that uses open_clip), in their own
# environment with the torch and torchvision open_clip imports beside. In .venv they are
# skipped and say so; here a missing open_clip fails them (LEGO_REQUIRE_CLIP=1).
clip-test:
	$(MAKE) setup VENV=$(CLIP_VENV) TORCH="$(CLIP_TORCH)" EXTRAS=test,clip
	LEGO_REQUIRE_CLIP=1 $(CLIP_VENV)/bin/python -m pytest -q -rs -m clip tests

# The course as static HTML (site/index.html, a page per notebook), from the stored, executed notebooks.
site: $(STAMP)
	$(BIN)/python docs/site.py --out site

unit: $(STAMP)
	$(BIN)/python -m pytest -q tests

notebooks: $(STAMP)
	$(BIN)/python -m pytest -q notebooks --nbval --nbval-current-env \
		--nbval-sanitize-with tests/nbval_sanitize.cfg

# Regenerate data/synthetic/ (equal to the shipped files to 1e-6 m; --force: it replaces them).
data: $(STAMP)
	$(BIN)/lego build-data --force

# Rebuild every shipped file of the ICT head from the packed model (ICT_SOURCE; ICT-FaceKit, MIT):
# the head and exemplar pairs, D_S (the `face` preset), MAGE and each style's D_T (the auto recipe
# at CPU size, and the tiny preset's). About 2 h on 2 cores; it replaces the shipped files (--force).
ICT_SOURCE ?= ../shared/ict/ict_face_model_light.npz
ICT_STYLES ?= cartoon goblin ogre alien elf
ict-data: $(STAMP)
	$(BIN)/lego build-data --model ict --from $(ICT_SOURCE) --force
	LEGO_THREADS=1 $(BIN)/lego pretrain --model ict --preset face --out data/ict/ds.pt --force
	$(BIN)/lego train-mage --model ict --force
	for s in $(ICT_STYLES); do \
	  $(BIN)/lego finetune --model ict --style $$s --preset auto --steps 1500 --pool 300 --force || exit 1; \
	  $(BIN)/lego finetune --model ict --style $$s --preset tiny --force || exit 1; \
	done

clean:
	rm -rf $(VENV) $(CLIP_VENV) demo_out
