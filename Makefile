# The README's two commands: `make demo` (main job on the synthetic benchmark) and `make test`.
# Both create or refresh the local virtual environment first; that step is idempotent.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.stamp-setup

.PHONY: setup demo test test-fast clean-venv

$(STAMP): environment.txt environment-nodeps.txt scripts/setup.sh
	bash scripts/setup.sh $(PY) $(VENV)
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(BIN)/python -m t2s.demo

test: setup
	bash scripts/test.sh $(BIN)

test-fast: setup
	$(BIN)/python -m pytest -q -m "not slow" tests

clean-venv:
	rm -rf $(VENV)
