# The two entry points of the README. Both set up .venv on first use (scripts/bootstrap).
VENV ?= .venv
export DILU_VENV := $(VENV)
export HF_HUB_OFFLINE := 1
ARGS ?=

.PHONY: drive test lint docs

# The main job drives with the distilled student (docs/distill.md): SmolLM2-135M and the
# round-9 adapter dilu ships, merged into the model once on first use (Q8_0, about 15 s),
# asked the brief 0-shot question it was trained on. It completes more protocol episodes than
# `dilu drive`'s own defaults (Gemma 3 270M, 3 shots) with a tenth of the prompt, at under a
# second a decision; `make drive DRIVER=` drives with those defaults.
DRIVER ?= --model-path smollm2-135m-driver-r9-q8 --description brief --few-shot 0

drive:
	@scripts/bootstrap run
	$(VENV)/bin/dilu drive $(DRIVER) $(ARGS)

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
