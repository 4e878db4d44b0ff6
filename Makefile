# Shortcuts for the README's commands.
VENV ?= .venv
PIPFLAGS ?=
PY := $(VENV)/bin/python

.PHONY: setup main identify test test-slow lint typecheck bench figures

setup:
	python3 -m venv $(VENV)
	$(PY) -m pip install $(PIPFLAGS) --upgrade pip
	$(PY) -m pip install $(PIPFLAGS) torch==2.13.0
	$(PY) -m pip install $(PIPFLAGS) -e ".[all]"

main: setup
	$(PY) agents/evaluate.py --out results --jobs 2

identify:
	$(VENV)/bin/dbb-gym identify --configuration 1 --samples 7 --json out/identify.json
	$(VENV)/bin/dbb-gym observability --configurations 1 --out out/observability

test:
	$(PY) -m pytest

test-slow:
	$(PY) -m pytest -m slow

lint:
	$(VENV)/bin/ruff check dbb_gym tests agents

typecheck:
	$(VENV)/bin/mypy

bench:
	$(VENV)/bin/dbb-gym bench

figures:
	$(VENV)/bin/dbb-gym observability --out docs/observability
	$(VENV)/bin/dbb-gym yaw-study --out docs/yaw
	for s in static dynamic realistic; do \
		$(VENV)/bin/dbb-gym reproduce $$s --out docs/reproduce/$$s --quiet; \
		$(VENV)/bin/dbb-gym reproduce $$s --out docs/reproduce/$$s-no-shield --no-shield --quiet; \
	done
	$(VENV)/bin/dbb-gym bench --json docs/bench.json --plot docs/bench.png
