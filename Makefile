# The few commands a newcomer needs. Everything runs inside .venv.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: install demo serve migrate test lint bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q -U pip

install: $(BIN)/python          ## create .venv, install the service with its dev tools, compile the kernels
	$(BIN)/pip install -q -e '.[dev]'
	$(BIN)/pip install -q -e ./clients/python
	$(BIN)/python -m app warm

demo: install                   ## a running service on 127.0.0.1:8000 with a simulated device
	$(BIN)/python -m app demo --serve

serve: install                  ## the service alone
	$(BIN)/python -m app serve

test: install                   ## the whole test suite (ruff, mypy, then pytest)
	$(BIN)/ruff check app tests bench clients
	$(BIN)/ruff format --check app tests bench clients
	$(BIN)/mypy
	$(BIN)/python -m pytest -n 2 --dist loadgroup

lint: install
	$(BIN)/ruff check app tests bench clients
	$(BIN)/ruff format --check app tests bench clients
	$(BIN)/mypy

bench: install                  ## print the benchmark tables (core, HTTP service, history browser)
	$(BIN)/python bench/bench_core.py
	$(BIN)/python bench/bench_service.py
	$(BIN)/python bench/bench_ui.py

migrate: install                ## upgrade the database schema (DATABASE_URL) to the head
	$(BIN)/python -m app migrate

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
