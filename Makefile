# `make test` is the one test command (CI runs it through .ci/run).
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-dev

.PHONY: test install bench-solvers clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -c constraints.txt -e ".[train,dev]"
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

bench-solvers: $(STAMP)
	$(PY) benchmarks/solvers.py

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
