PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv test demo notebooks clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	$(BIN)/pip install -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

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

demo: $(STAMP)
	$(BIN)/ttsa3r demo --out demo_output

# re-execute notebooks/*.ipynb in place (outputs saved), e.g. after retraining the default model
notebooks: $(STAMP)
	$(BIN)/python notebooks/execute.py

clean:
	rm -rf $(VENV) demo_output
