# The README's two commands: `make demo` and `make test`. Each does its own set-up on a fresh Debian 12 machine.
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip install -q -c constraints.txt
DEBS   := $(VENV)/.debian-packages
STAMP  := $(VENV)/.installed
DEMO_DIR ?= demo-output

.PHONY: demo test test-quick bench setup clean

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

demo: $(STAMP)
	$(VENV)/bin/spacedeform demo $(DEMO_DIR)

test: $(STAMP)
	$(PY) -m pytest -q

test-quick: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

bench: $(STAMP)
	$(PIP) -e '.[test,bench]'
	$(PY) benchmarks/bench_mvc.py
	$(PY) benchmarks/bench_green.py
	$(PY) benchmarks/bench_harmonic.py
	$(PY) benchmarks/bench_pmvc.py --work-group --precision
	$(PY) benchmarks/bench_volume.py

clean:
	rm -rf $(VENV) $(DEMO_DIR) build *.egg-info
