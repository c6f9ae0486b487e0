# The two Quickstart commands. Each sets itself up on a fresh clone (scripts/setup.sh).
.PHONY: setup demo test

setup:
	@scripts/setup.sh

demo: setup
	.venv/bin/starnetd demo

test: setup
	.venv/bin/python -m pytest -q
