# lpjax developer entry points. `make demo` and `make test` work on a fresh clone.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
STAMP_RUN  := $(VENV)/.stamp-run
STAMP_TEST := $(VENV)/.stamp-test

.PHONY: demo test test-slow lint format bench clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip

$(STAMP_RUN): pyproject.toml | $(PY)
	$(PIP) install --quiet -e .
	touch $@

$(STAMP_TEST): pyproject.toml | $(PY)
	$(PIP) install --quiet -e ".[test,bench]"
	$(PY) -m ipykernel install --user --name python3 >/dev/null
	touch $@ $(STAMP_RUN)

demo: $(STAMP_RUN)
	$(PY) -m lpjax.demo --out out

lint: $(STAMP_TEST)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP_TEST)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

# The default suite excludes tests marked slow (full planner solves, long oracle
# runs); `make test-slow` runs only those.
test: lint
	$(PY) -m pytest -n 2 -q -m "not slow" tests

test-slow: $(STAMP_TEST)
	$(PY) -m pytest -n 2 -q -m slow tests

bench: $(STAMP_TEST)
	$(PY) -m lpjax.cli bench --out out/bench

clean:
	rm -rf $(VENV) out .pytest_cache
