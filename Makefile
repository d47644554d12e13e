# The two entry points of the README. Both set up .venv on first use (scripts/bootstrap).
VENV ?= .venv
export DILU_VENV := $(VENV)
export HF_HUB_OFFLINE := 1
ARGS ?=

.PHONY: drive test lint docs

drive:
	@scripts/bootstrap run
	$(VENV)/bin/dilu drive $(ARGS)

test:
	@scripts/bootstrap test
	$(VENV)/bin/python -m pytest $(ARGS)

lint:
	@scripts/bootstrap test
	$(VENV)/bin/ruff check src tests benchmarks examples
	$(VENV)/bin/mypy

docs:
	@scripts/bootstrap test
	$(VENV)/bin/mkdocs build --strict
