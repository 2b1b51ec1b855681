# mpdopt: one virtual environment, reused across targets.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# one test process per core (tests/conftest.py says what runs together)
TEST_WORKERS ?= 2

.PHONY: install demo test bench schema clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/mpdopt solve problems/cartpole-swingup.toml --out results/demo

test: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup

bench: $(STAMP)
	$(BIN)/pip install --quiet -e '.[bench]'
	$(BIN)/python bench/run.py
	$(BIN)/python bench/startup.py
	$(BIN)/python bench/constraints.py
	$(BIN)/python bench/mpc.py
	$(BIN)/python bench/tape.py
	$(BIN)/python bench/compile_time.py
	$(BIN)/python bench/write.py
	$(BIN)/python bench/robustness.py --variants 20

schema: $(STAMP)
	$(BIN)/mpdopt schema > schemas/problem.schema.json

clean:
	rm -rf $(VENV) results .pytest_cache build *.egg-info
