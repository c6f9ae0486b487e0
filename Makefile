# The Quickstart commands. Each sets itself up on a fresh clone (scripts/setup.sh).
.PHONY: setup demo test lint

setup:
	@scripts/setup.sh

demo: setup
	.venv/bin/starnetd demo

lint: setup
	.venv/bin/ruff check starnetd tests
	.venv/bin/ruff format --check starnetd tests
	.venv/bin/mypy
	.venv/bin/lint-imports

test: setup
	.venv/bin/python -m pytest -q
