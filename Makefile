# Every target creates .venv itself when it is missing.
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test test-fast bench lint venv clean screenshots

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

# the paper's scenario, every service its own process, in lockstep (deterministic, about a minute);
# real time: .venv/bin/shipsync up paper --clock realtime --speed 10
run: $(STAMP)
	$(VENV)/bin/shipsync up paper --clock lockstep --out runs/latest

# the whole suite, slow integration tests included
test: $(STAMP)
	$(VENV)/bin/pytest -q --durations=25

# the unit tests only (no process, no bus): under a minute
test-fast: $(STAMP)
	$(VENV)/bin/pytest -q -m "not slow"

# BASELINE=REF: that commit's `shipsync sim` runs interleaved with this build's (side by side in one run)
BASELINE ?= HEAD~1
bench: $(STAMP)
	$(PY) -m benchmarks.run --out docs/BENCHMARKS.md --baseline $(BASELINE)

# ruff; the layers and the absence of cycles (import-linter) and mypy, both on the package as it installs
# (the editable install maps folders through an import hook that neither tool follows)
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	rm -rf build/lint
	$(PY) -m pip install -q --no-deps --no-build-isolation --no-compile --target build/lint .
	cd build/lint && ../../$(VENV)/bin/lint-imports ../../pyproject.toml
	$(VENV)/bin/mypy --config-file pyproject.toml build/lint/shipsync

clean:
	rm -rf $(VENV) runs

# docs/screenshots/: the web viewer on a recording and on a live run, in headless Chromium (a few minutes)
screenshots: $(STAMP)
	$(PY) -m benchmarks.screenshots
