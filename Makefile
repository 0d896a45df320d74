# `make run` and `make test` set everything up on a fresh machine (a .venv in this folder).
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.emts-installed

.PHONY: run test test-slow setup clean-venv

$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

setup: $(STAMP)

## The main job on its embedded default (MetaDrive in-process, a short real run).
run: $(STAMP)
	$(VENV)/bin/emts demo --out runs/demo

## The test suite (default: fast tests; real MetaDrive episodes included).
test: $(STAMP)
	$(PY) -m pytest -q

## Slow tests (longer training / evaluation runs).
test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

clean-venv:
	rm -rf $(VENV)
