# dipctl: `make demo` and `make test` do all the set-up on a fresh machine (Python >= 3.11).
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# `make test-oldest`: a second environment holding exactly the lower bounds of the dependencies.
OLDEST     ?= .venv-oldest
OLDEST_BIN := $(OLDEST)/bin

.PHONY: demo test test-oldest lint paper bench docs clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

demo: $(STAMP)  ## LQR vs MPC (vs eMPC) on the default scenario, the study's case 1
	$(BIN)/dipctl compare

test: $(STAMP)  ## the whole test suite
	$(BIN)/python -m pytest

$(OLDEST)/.installed: pyproject.toml requirements-oldest.txt
	rm -rf $(OLDEST)
	$(PYTHON) -m venv $(OLDEST)
	$(OLDEST_BIN)/python -m pip install --quiet --upgrade pip
	$(OLDEST_BIN)/python -m pip install --quiet --only-binary=:all: -r requirements-oldest.txt
	$(OLDEST_BIN)/python -m pip install --quiet --no-deps -e .
	$(OLDEST_BIN)/python -c "import tomllib; print(*tomllib.load(open('pyproject.toml', 'rb'))\
	['project']['optional-dependencies']['dev'], sep='\n')" > $(OLDEST)/dev.txt
	$(OLDEST_BIN)/python -m pip install --quiet -r $(OLDEST)/dev.txt -c requirements-oldest.txt
	$(OLDEST_BIN)/python -m pip check
	touch $@

test-oldest: $(OLDEST)/.installed  ## the suite on the oldest supported dependencies (requirements-oldest.txt)
	$(OLDEST_BIN)/python -m pytest

paper: $(STAMP)  ## the study reproduced: report/report.html with figures
	$(BIN)/dipctl report --format html

bench: $(STAMP)  ## benchmarks (not in the tests): build vs PPOPT, online cost, closed loop
	$(BIN)/python -m pip install --quiet -e ".[bench]"
	$(BIN)/python benchmarks/peers.py
	$(BIN)/python benchmarks/online.py
	$(BIN)/python benchmarks/closed_loop.py
	$(BIN)/python benchmarks/mpc_steps.py
	$(BIN)/python benchmarks/complexity.py

docs: $(STAMP)  ## the documentation site: site/index.html (mkdocs; fails on a broken reference)
	$(BIN)/python -m pip install --quiet -e ".[docs]"
	$(BIN)/mkdocs build --strict

lint: $(STAMP)
	$(BIN)/ruff check .

clean:
	rm -rf $(VENV) $(OLDEST) build site *.egg-info .pytest_cache .ruff_cache
