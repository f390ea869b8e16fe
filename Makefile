# Every user-facing target runs setup first; setup is idempotent and returns at once when nothing changed.
PY := .venv/bin/python
CLI := .venv/bin/ms-imagine

.PHONY: setup test quickstart bench clean-venv

setup:
	@bash setup.sh

test: setup
	$(PY) -m pytest

quickstart: setup
	$(CLI) quickstart

# make bench [SECTIONS="experts shipped pickpart flow-steps demo-table"] (default: all but demo-table)
bench: setup
	bash .ci/bench $(SECTIONS)

clean-venv:
	rm -rf .venv
