# The two commands a newcomer needs: `make demo` and `make test`. Both install what they need.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

.PHONY: setup test demo bench clean

setup: $(STAMP)

# Idempotent: the stamp is rebuilt only when the venv is missing or pyproject.toml / this file changed. The ray
# extra is installed so that `make test` runs generate on a local Ray cluster (issue 16).
$(STAMP): pyproject.toml Makefile
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,ray]'
	touch $(STAMP)

test: setup
	$(BIN)/python -m pytest -q

demo: setup
	$(BIN)/raft-gym demo

bench: setup
	$(BIN)/raft-gym bench

clean:
	rm -rf $(VENV) build *.egg-info
