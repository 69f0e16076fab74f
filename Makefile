# The two commands of this project (see README.md):
#   make demo   sets up .venv and runs the main job on its embedded default
#   make test   sets up .venv and runs the test suite
VENV ?= .venv
PY := $(VENV)/bin/python
PYTHON ?= python3

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -U pip
	# The CPU build of torch (a plain `torch` requirement would pull a multi-GB CUDA build).
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev,export,sim,drivers,onnx,tflite,signing,record,campaign]'
	touch $@

# python-can's own back-to-back suite for the installed python-can, from its sdist into the git-ignored
# .cache/peer-tests/ (tests/peer/ runs it against edge_sim; it skips, saying why, when the fetch failed).
# A no-op once fetched, so it also reaches a venv made before it existed.
peer-tests: $(VENV)/.installed
	.ci/fetch_peer_tests.sh $(PY)

setup: $(VENV)/.installed peer-tests

test: $(VENV)/.installed peer-tests
	$(PY) -m pytest -q

test-fast: $(VENV)/.installed peer-tests
	$(PY) -m pytest -q -m "not slow"

# Mutation score of the device core (a benchmark: about an hour, never part of `make test`); see
# benchmarks/mutation_score.py. ARGS="--only control" or ARGS="--report" narrow it.
mutation: $(VENV)/.installed
	$(PY) benchmarks/mutation_score.py $(ARGS)

demo: $(VENV)/.installed
	$(VENV)/bin/edge run balancer --sim

.PHONY: setup peer-tests test test-fast mutation demo
