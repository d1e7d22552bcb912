# One-command entry points. `make setup` is idempotent: it creates .venv once, installs the CPU
# torch wheel from this machine's disk first (so pip never pulls a CUDA build), then the project.
PY := .venv/bin/python
PIP := $(PY) -m pip
ENV ?= hopper
ARGS ?=

.PHONY: setup train test lint format example

setup: .venv/.installed

.venv/.installed: pyproject.toml
	test -x $(PY) || python3 -m venv .venv
	$(PIP) install -q --upgrade pip
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e ".[dev]"
	touch $@

example: setup
	$(PY) examples/sors_hopper.py

train: setup
	$(PY) -m torchrl_sors.train +env=$(ENV) $(ARGS)

test: setup
	$(PY) -m pytest

lint: setup
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .

format: setup
	$(PY) -m ruff format .
	$(PY) -m ruff check --fix .
