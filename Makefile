# Set-up is automatic: every target below first builds the virtual
# environment in .venv (once, and again when pyproject.toml changes).
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed

.PHONY: demo test test-fast bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

## demo: render the embedded default scene to out/demo/ (arrays and a PNG) and
## write the default synthetic capture (DNG frames, capture.json, truth.json)
demo: $(STAMP)
	mkdir -p out/demo
	$(VENV)/bin/shadowfit render --default -o out/demo/render.npz --png out/demo/radiance.png
	$(VENV)/bin/shadowfit synth --default -o out/demo/capture --force

## test: the whole test suite, in two processes (most of its time is XLA
## compilation, one thread each); a file stays in one process so that its
## tests share their compiled functions
test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile

## test-fast: the suite without tests marked slow
test-fast: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile -m "not slow"

## bench: benchmarks (tables + JSON/PNG in bench/results/): analytic throughput, speed against
## error, fit speed (installs the bench extra, optimistix, for the comparison)
bench: $(STAMP)
	$(PY) -m pip install --quiet -e ".[test,bench]"
	$(PY) bench/irradiance_throughput.py
	$(PY) bench/speed_vs_error.py
	$(PY) bench/fit_speed.py

clean:
	rm -rf $(VENV) out bench/results .pytest_cache
