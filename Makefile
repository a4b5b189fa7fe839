# The README's two commands: `make demo` and `make test`. Each does its own set-up on a fresh Debian 12 machine.
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip install -q -c constraints.txt
DEBS   := $(VENV)/.debian-packages
STAMP  := $(VENV)/.installed
# The Blender venv (bpy from PyPI, for the add-on's tests and bench_blender): Debian's python3 (3.11, as bpy 5.0 needs)
BLENDER_VENV  := $(VENV)/blender
BLENDER_STAMP := $(BLENDER_VENV)/.installed
BPY           := bpy==5.0.1
DEMO_DIR ?= demo-output

.PHONY: demo test test-quick bench setup clean blender-venv docs

setup: $(STAMP)

$(DEBS): scripts/ensure-debian-packages.sh
	bash scripts/ensure-debian-packages.sh
	@mkdir -p $(VENV) && touch $@

$(VENV)/bin/python: | $(DEBS)
	/usr/bin/python3 -m venv --system-site-packages $(VENV)

$(STAMP): $(DEBS) $(VENV)/bin/python setup.cfg pyproject.toml constraints.txt
	$(PIP) --upgrade pip
	$(PIP) -e '.[test]'
	$(PY) -c "import numpy, pyopencl, pyopenvdb; assert numpy.__version__ < '2'"
	touch $@

$(BLENDER_STAMP): $(DEBS) constraints.txt
	/usr/bin/python3 -m venv $(BLENDER_VENV)
	$(BLENDER_VENV)/bin/python -m pip install -q -c constraints.txt '$(BPY)' 'numpy>=1.26'
	$(BLENDER_VENV)/bin/python -c "import bpy, numpy; assert numpy.__version__ < '2'"
	touch $@

blender-venv: $(BLENDER_STAMP)

demo: $(STAMP)
	$(VENV)/bin/spacedeform demo $(DEMO_DIR)

test: $(STAMP) $(BLENDER_STAMP)
	$(PY) -m pytest -q

test-quick: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

# The documentation (docs/_build/html/index.html): every gallery example executed, Sphinx warnings as errors
docs: $(STAMP)
	$(PIP) -e '.[test,docs]'
	$(PY) -m sphinx -W --keep-going -b html docs docs/_build/html

bench: $(STAMP) $(BLENDER_STAMP)
	bash scripts/ensure-debian-packages.sh bench
	$(PIP) -e '.[test,bench]'
	$(PY) benchmarks/bench_mvc.py
	$(PY) benchmarks/bench_green.py
	$(PY) benchmarks/bench_harmonic.py
	$(PY) benchmarks/bench_pmvc.py --work-group --precision
	$(PY) benchmarks/bench_volume.py
	$(PY) benchmarks/bench_blender.py
	$(PY) benchmarks/bench_arap.py

clean:
	rm -rf $(VENV) $(DEMO_DIR) build *.egg-info docs/_build docs/api docs/auto_examples docs/sg_execution_times.rst
