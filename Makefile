PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv lint test test-compat demo notebooks clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	$(BIN)/pip install -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

# ruff (pyproject.toml's [tool.ruff]): the lint rules and the formatting, checked, nothing changed
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# The suite in TEST_JOBS pytest-xdist workers, whole test modules each (their module fixtures compile once; the
# suite is mostly XLA compiles, about one core each). PYTEST_ARGS adds pytest arguments (e.g. -m "not slow").
# A run still going after TEST_TIMEOUT_MIN minutes (CI allows 90) gets SIGINT, so pytest reports where each
# test stood, then SIGKILL 60 s later, and fails with timeout's exit status 124. A single test past
# faulthandler_timeout (pyproject.toml) prints every thread's stack and goes on.
TEST_JOBS ?= 2
TEST_TIMEOUT_MIN ?= 75
PYTEST_ARGS ?=

test: $(STAMP)
	@timeout --signal=INT --kill-after=60 $(TEST_TIMEOUT_MIN)m \
	  $(BIN)/python -m pytest -n $(TEST_JOBS) --dist loadfile $(PYTEST_ARGS); rc=$$?; \
	  if [ $$rc -eq 124 ]; then echo "make test: stopped at the suite's limit of $(TEST_TIMEOUT_MIN) min" \
	    "(TEST_TIMEOUT_MIN); the report above shows where each test stood"; fi; exit $$rc

# The compatibility run: Python 3.12 (PY312: python3.12 on PATH, else pyenv's), the newest jax, flax, optax and
# orbax-checkpoint that pip resolves, no torch (the torch tests skip by their marker), the quick loop
# (-m "not slow and not torch"). A venv of its own, rebuilt from scratch whenever pyproject.toml changes.
PY312 ?= $(shell for p in python3.12 $(HOME)/.pyenv/versions/3.12*/bin/python3.12; do \
  $$p -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null && { echo $$p; break; }; done)
COMPAT := .venv-compat
COMPAT_STAMP := $(COMPAT)/.installed
COMPAT_TIMEOUT_MIN ?= 45
# the test extra (pyproject.toml) without torch
COMPAT_TEST_PKGS := pytest 'pytest-xdist>=3.8' 'pytest-timeout>=2.3' chex nbclient nbformat ipykernel trimesh plyfile \
  scipy evo 'viser>=1.1' 'rerun-sdk>=0.46' 'pycolmap>=4'

$(COMPAT_STAMP): pyproject.toml Makefile
	@test -n "$(PY312)" || { echo "make test-compat: no Python 3.12 found (set PY312=/path/to/python3.12)"; exit 1; }
	rm -rf $(COMPAT)
	$(PY312) -m venv $(COMPAT)
	$(COMPAT)/bin/pip install -q --upgrade pip
	$(COMPAT)/bin/pip install -q --upgrade -e . jax flax optax orbax-checkpoint $(COMPAT_TEST_PKGS)
	touch $(COMPAT_STAMP)

test-compat: $(COMPAT_STAMP)
	@$(COMPAT)/bin/python -c 'import sys, jax, jaxlib, flax, optax; print("make test-compat: python", \
	  sys.version.split()[0], "jax", jax.__version__, "jaxlib", jaxlib.__version__, "flax", flax.__version__, \
	  "optax", optax.__version__)'
	@timeout --signal=INT --kill-after=60 $(COMPAT_TIMEOUT_MIN)m \
	  $(COMPAT)/bin/python -m pytest -n $(TEST_JOBS) --dist loadfile -m "not slow and not torch" $(PYTEST_ARGS); \
	  rc=$$?; if [ $$rc -eq 124 ]; then echo "make test-compat: stopped at its limit of $(COMPAT_TIMEOUT_MIN) min"; fi; \
	  exit $$rc

demo: $(STAMP)
	$(BIN)/ttsa3r demo --out demo_output

# re-execute notebooks/*.ipynb in place (outputs saved), e.g. after retraining the default model
notebooks: $(STAMP)
	$(BIN)/python notebooks/execute.py

clean:
	rm -rf $(VENV) $(COMPAT) demo_output
