# scanrig: `make demo` builds a rig from the built-in virtual subject; `make test` runs the tests.
# Both set the project up first (a .venv in the checkout, and the npm parts) when needed.

PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.scanrig-installed
MEDIAPIPE_VERSION := 0.10.21
DEMO   := demo

.PHONY: setup blender demo view test bench bench-quick bench-population bench-population-quick bench-capture bench-play bench-puppet-subject bench-deltas bench-batch bench-build-scale bench-editor clean

setup: $(STAMP)

$(STAMP): pyproject.toml package.json package-lock.json
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (scanrig needs Python 3.11; set PYTHON=...)" >&2; exit 1; }
	@command -v npm >/dev/null 2>&1 || { echo "error: npm not found (needed for the glTF validator and the viewer; install Node.js 20+)" >&2; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test]"
	# MediaPipe's Face Mesh (the video tracker; its models ship in this wheel, not in 0.10.30+):
	# without its declared dependencies, which pin numpy<2 (what it needs to import is in pyproject.toml)
	$(PY) -m pip install --quiet --no-deps "mediapipe==$(MEDIAPIPE_VERSION)"
	npm ci --no-audit --no-fund --loglevel=error
	@touch $(STAMP)

# Blender as a Python module (bpy 4.5 LTS) in its own venv: it pins numpy<2, so it cannot share .venv.
# `scanrig export --format fbx` and the Blender round-trip tests run it as a subprocess
# (override its interpreter with SCANRIG_BLENDER_PYTHON). The bpy wheel is ~370 MB.
BLENDER_VENV  := .venv-blender
BLENDER_STAMP := $(BLENDER_VENV)/.bpy-installed

blender: $(BLENDER_STAMP)

$(BLENDER_STAMP):
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (bpy 4.5 needs Python 3.11; set PYTHON=...)" >&2; exit 1; }
	$(PYTHON) -m venv $(BLENDER_VENV)
	$(BLENDER_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(BLENDER_VENV)/bin/python -m pip install --quiet "bpy==4.5.*"
	@touch $(BLENDER_STAMP)

demo: setup
	$(VENV)/bin/scanrig synth $(DEMO)/scans --subject builtin --seed 0
	$(VENV)/bin/scanrig build $(DEMO)/scans -o $(DEMO)/rig --jobs 2
	@echo "next: make view   (or: .venv/bin/scanrig view $(DEMO)/rig; source .venv/bin/activate puts scanrig on the PATH)"

# The demo rig in the web browser (after `make demo`).
view: setup
	@test -f $(DEMO)/rig/rig.json || { echo "error: no demo rig in $(DEMO)/rig: run make demo first" >&2; exit 1; }
	$(VENV)/bin/scanrig view $(DEMO)/rig

test: setup
	$(PY) -m pytest -q

bench: setup
	$(VENV)/bin/scanrig bench --out bench-results
	$(VENV)/bin/scanrig bench --population 12 --sealed --out bench-results

# The population benchmark alone: 12 subjects of the sealed seeds (full size), or a quick look.
bench-population: setup
	$(VENV)/bin/scanrig bench --population 12 --sealed --out bench-results

bench-population-quick: setup
	$(VENV)/bin/scanrig bench --population 12 --sealed --quick --out bench-results

bench-quick: setup
	$(VENV)/bin/scanrig bench --quick --out bench-results

# The capture stage (300 frames at 640x480, live frame rate) and playback (rig evaluation, puppeteering).
bench-capture: setup
	$(PY) benchmarks/bench_capture.py --sensor kinect1 --frames 300 --runs 3

bench-play: setup
	$(PY) benchmarks/bench_runtime.py
	$(PY) benchmarks/bench_puppet.py

# Puppeteering on webcam videos of the subject (not of its rig): 3 tuning subjects, 300 frames,
# with three expressions in the rig that never act in the video (their weight is false firing).
HELD_OUT := mouthRight,jawForward,browDown_L
bench-puppet-subject: setup
	$(PY) benchmarks/bench_puppet_subject.py --subjects 3 --frames 300 --held-out $(HELD_OUT) --out bench-results

# Clean deltas before/after (motion outside each region, folds, accuracy) on 4 sealed subjects.
bench-deltas: setup
	$(PY) benchmarks/bench_deltas.py --sealed 4 --out bench-results

# scanrig batch: 3 ICT subjects x 12 expressions on 1 and 2 Dask workers, and a projection.
bench-batch: setup
	$(PY) benchmarks/bench_batch.py --subjects 3 --out bench-results

# scanrig build on the ICT subject with all 62 expressions (--jobs 2): wall time, peak memory, failures.
bench-build-scale: setup
	$(PY) benchmarks/bench_build_scale.py --out bench-results

# The correspondence editor: a damaged jawOpen fixed with pins and a mask; re-solve and page-update times.
bench-editor: setup
	$(PY) benchmarks/bench_editor.py --json

clean:
	rm -rf $(DEMO) bench-results .pytest_cache
