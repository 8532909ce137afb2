# Two commands (README): `make demo` and `make test`. Each sets itself up on a fresh machine.
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup demo test lint bench clean

setup:
	@./scripts/setup.sh

demo: setup
	$(BIN)/hyloc demo

lint: setup
	$(BIN)/ruff check .
	$(BIN)/mypy

test: setup lint
	$(BIN)/python -m pytest -q

bench: setup
	$(BIN)/python bench/bus.py

clean:
	rm -rf out .pytest_cache .mypy_cache .ruff_cache
