# Every target creates .venv itself when it is missing.
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test bench lint venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

# the paper's scenario, every service its own process, in lockstep (deterministic, about a minute);
# real time: .venv/bin/shipsync up scenarios/paper.toml --clock realtime --speed 10
run: $(STAMP)
	$(VENV)/bin/shipsync up scenarios/paper.toml --clock lockstep --out runs/latest

test: $(STAMP)
	$(VENV)/bin/pytest -q

bench: $(STAMP)
	$(PY) -m benchmarks.run --out docs/BENCHMARKS.md

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) runs
