# Set-up is automatic: every target below first builds the virtual
# environment in .venv (once, and again when pyproject.toml changes).
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed

.PHONY: demo test test-fast validate bench clean chromium

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

## chromium: the headless browser that the report tests drive (tests/browser.py), Debian's
## chromium package; installed with apt-get when none is found and make runs as root, else a
## line says how to install it (those tests then fail, naming the command)
CHROMIUM_INSTALL = apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends chromium
chromium:
	@if [ -n "$$SHADOWFIT_CHROMIUM" ] || command -v chromium >/dev/null || command -v chromium-browser >/dev/null || command -v google-chrome >/dev/null; then \
		:; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		echo "chromium is missing; installing it: $(CHROMIUM_INSTALL)"; \
		$(CHROMIUM_INSTALL); \
	else \
		echo "chromium is missing: the browser tests will fail; install it as root with: $(CHROMIUM_INSTALL)"; \
	fi

## demo: the whole path on the embedded default (shadowfit demo): synthesise the default scene as
## DNG frames, fit, check the inverse-square and cosine laws, write the calibration report;
## everything in out/demo/, the report at out/demo/report/report.html
demo: $(STAMP)
	$(VENV)/bin/shadowfit demo -o out/demo --force

## test: the whole test suite, in two processes (most of its time is XLA
## compilation, one thread each); a file stays in one process so that its
## tests share their compiled functions
test: $(STAMP) chromium
	$(PY) -m pytest -q -n 2 --dist loadfile -m "not validation"

## test-fast: the suite without tests marked slow
test-fast: $(STAMP) chromium
	$(PY) -m pytest -q -n 2 --dist loadfile -m "not slow and not validation"

## validate: the statistical validation (fits over 60 noise seeds per realistic capture,
## tests/fit/test_realistic_ensembles.py) and the renderer's 10 000-scene finiteness sweep per
## dtype (tests/render/test_float32_sweep.py); about 5 minutes on 2 cores; CI runs it after the suite
validate: $(STAMP)
	$(PY) -m pytest -q -rP -n 2 --dist loadgroup -m validation tests/fit/test_realistic_ensembles.py tests/render/test_float32_sweep.py

## bench: benchmarks (tables + JSON/PNG in bench/results/): analytic throughput, speed against
## error, fit speed (installs the bench extra, optimistix, for the comparison)
bench: $(STAMP)
	$(PY) -m pip install --quiet -e ".[test,bench]"
	$(PY) bench/irradiance_throughput.py
	$(PY) bench/speed_vs_error.py
	$(PY) bench/fit_speed.py

clean:
	rm -rf $(VENV) out bench/results .pytest_cache
