# Every user-facing target runs setup first; setup is idempotent and returns at once when nothing changed.
PY := .venv/bin/python
CLI := .venv/bin/ms-imagine

.PHONY: setup test test-end-to-end quickstart bench clean-venv

setup:
	@bash setup.sh

# -n auto: one pytest worker per CPU core (pytest-xdist); the simulation tests are single-threaded;
# --durations: the slowest tests are listed, so the suite's time budget can be kept
test: setup
	$(PY) -m pytest -n auto --durations=25 -m "not end_to_end"

# the tests that run whole commands over minutes (pyproject's end_to_end marker); .ci/run runs them after `make test`
test-end-to-end: setup
	$(PY) -m pytest -n auto --durations=10 -m end_to_end

quickstart: setup
	$(CLI) quickstart

# make bench [SECTIONS="experts match poses frames shipped pickpart flow-steps demo-table pose-table place-long step-profile rest-data rest-train rest-table rlbench-demos rest-demos rest-refine confirm reproduce ema throughput demo-scaling demo-refine demo-refine-proxy demo-refine-precise canon canon-table report"]
# (default: experts match poses shipped pickpart flow-steps step-profile report; .ci/bench says what each one runs)
bench: setup
	bash .ci/bench $(SECTIONS)

clean-venv:
	rm -rf .venv
