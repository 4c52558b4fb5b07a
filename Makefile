# `make test` is the one test command (CI runs it through .ci/run).
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-dev

.PHONY: test install promtool bench-solvers clean dist docs

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -c constraints.txt -e ".[train,dev]"
	touch $(STAMP)

install: $(STAMP)

# lint first (ruff, the small rule set in pyproject.toml), then two workers (pytest-xdist): the
# suite is CPU-bound on one core per test; 2 cores here.  promtool (Debian's prometheus package)
# checks the shipped alert rules; installed where apt-get can as root, else those tests skip.
test: $(STAMP) promtool
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q -n 2

# promtool alone, taken out of Debian's prometheus package into the venv (no service installed or
# started, nothing listening); where apt-get cannot fetch it, the rules tests skip
promtool:
	@command -v promtool >/dev/null 2>&1 || [ -x $(VENV)/bin/promtool ] || { command -v apt-get >/dev/null 2>&1 && \
	  d=$$(mktemp -d) && cd $$d && { timeout 300 apt-get download -qq prometheus >/dev/null 2>&1 || \
	  { timeout 300 apt-get update -qq >/dev/null 2>&1 && timeout 300 apt-get download -qq prometheus >/dev/null 2>&1; }; } && \
	  dpkg-deb -x prometheus_*.deb x && cp x/usr/bin/promtool $(CURDIR)/$(VENV)/bin/promtool; rm -rf $$d; } || \
	  echo "promtool not available: the rules tests skip"

# sdist and wheel (the wheel holds the shipped models and configs) in dist/
dist: $(STAMP)
	$(PY) -m build --no-isolation --outdir dist .

# the manual (docs/, mkdocs-material) in site/; strict: a broken link or a missing page fails
docs: $(STAMP)
	$(VENV)/bin/mkdocs build --strict --site-dir site

bench-solvers: $(STAMP)
	$(PY) benchmarks/solvers.py

clean:
	rm -rf $(VENV) build dist site *.egg-info .pytest_cache

# Regenerate data, train every observer with the cpu profile, evaluate, write results/ and
# the model zoo.  Hours on a 2-core machine; not run by CI.
.PHONY: reproduce
reproduce: $(STAMP)
	VENV=$(VENV) bash scripts/reproduce.sh

# The runtime alone (no torch) in its own venv, then the one-command demo on loopback.
RT_VENV ?= .venv-runtime
.PHONY: demo
demo:
	test -x $(RT_VENV)/bin/python || python3 -m venv $(RT_VENV)
	$(RT_VENV)/bin/python -m pip install --quiet --disable-pip-version-check -c constraints.txt .
	cd /tmp && $(CURDIR)/$(RT_VENV)/bin/python -c "import importlib.util as u; assert u.find_spec('torch') is None, 'torch leaked into the runtime venv'"
	$(RT_VENV)/bin/edge-observer demo $(DEMO_ARGS)
