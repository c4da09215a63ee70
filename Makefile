# Two commands for a fresh machine: `make demo` (set up, run the main job) and `make test`.
# Each creates .venv when it is missing or when requirements.txt / setup.py changed.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
PYTEST_ARGS ?=

.PHONY: venv demo test test-fast bench reproduce clean

venv: $(STAMP)

$(STAMP): requirements.txt setup.py setup.cfg
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -r requirements.txt
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	$(BIN)/python tools/install_ament_hook.py
	touch $@

demo: $(STAMP)
	$(BIN)/magcla demo

# The whole suite, slow end-to-end tests included (CI runs exactly this).
# --durations: the slowest tests at the end of the log, to keep the suite's time in view.
# TEST_WORKERS pytest-xdist processes, each module on one of them and the tests that time a
# graph one after the other (test/conftest.py); TEST_WORKERS=0 runs it in this process.
# PYTEST: bytecode written even where the environment says not to (PYTHONDONTWRITEBYTECODE, as
# on the development machine): the suite starts hundreds of Python processes (nodes, commands,
# xdist workers); without it, each compiles the package again and each pytest process rewrites
# every test module's asserts again (collecting the suite: 7.9 s of CPU, 3.7 s with bytecode).
TEST_WORKERS ?= 2
XDIST = $(if $(filter 0,$(TEST_WORKERS)),-p no:xdist,-n $(TEST_WORKERS) --dist loadgroup)
PYTEST = PYTHONDONTWRITEBYTECODE= $(BIN)/python -m pytest
test: $(STAMP)
	$(PYTEST) -q $(XDIST) --durations=15 $(PYTEST_ARGS) test

# Everything but the tests marked slow, for a quick loop while editing.
test-fast: $(STAMP)
	$(PYTEST) -q $(XDIST) -m 'not slow' $(PYTEST_ARGS) test

bench: $(STAMP)
	$(BIN)/python bench/bench_env.py

# Start or resume the paper's training runs, export and evaluate them (hours; see
# docs/training.md): two runs side by side, the campaign's way (1.24x the throughput of one at a
# time there). Options: REPRODUCE_ARGS='--only block-magcla-sher --epochs 200'
# (one at a time unless --parallel 2 is among them).
REPRODUCE_ARGS ?= --parallel 2
reproduce: $(STAMP)
	$(BIN)/python tools/reproduce.py $(REPRODUCE_ARGS)

clean:
	rm -rf $(VENV) build install log
