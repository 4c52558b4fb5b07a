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

# Regenerate data, train every observer with the cpu profile, evaluate, write results/.
# Hours on a 2-core machine; not run by CI.  Two fits run at a time, one thread each.
BENCHES := rd-exp rd-pt arz
KINDS := feedforward recurrent lstm
.PHONY: reproduce
reproduce: $(STAMP)
	mkdir -p data runs
	for b in $(BENCHES); do \
	  $(VENV)/bin/observer-sim generate $$b --n 1000 --seed 1 --out data/$$b-train.npz && \
	  $(VENV)/bin/observer-sim generate $$b --n 100 --seed 2 --out data/$$b-test.npz || exit 1; \
	done
	for b in $(BENCHES); do for k in $(KINDS); do \
	  [ -f runs/$$b-$$k/model.pt ] || echo "$$b $$k"; done; done | \
	  xargs -P 2 -L 1 sh -c '$(VENV)/bin/observer-train fit $$0 --model $$1 --profile cpu \
	    --train data/$$0-train.npz --test data/$$0-test.npz --out runs/$$0-$$1 \
	    $$( [ -f runs/$$0-$$1/checkpoint.pt ] && echo --resume ) > runs/$$0-$$1.log 2>&1'
	for b in $(BENCHES); do for k in $(KINDS); do \
	  $(VENV)/bin/observer-train evaluate runs/$$b-$$k --test data/$$b-test.npz || exit 1; done; done
	$(VENV)/bin/observer-train report runs/*-*/

# The runtime alone (no torch) in its own venv, then the one-command demo on loopback.
RT_VENV ?= .venv-runtime
.PHONY: demo
demo:
	test -x $(RT_VENV)/bin/python || python3 -m venv $(RT_VENV)
	$(RT_VENV)/bin/python -m pip install --quiet --disable-pip-version-check -c constraints.txt .
	cd /tmp && $(CURDIR)/$(RT_VENV)/bin/python -c "import importlib.util as u; assert u.find_spec('torch') is None, 'torch leaked into the runtime venv'"
	$(RT_VENV)/bin/edge-observer demo $(DEMO_ARGS)
