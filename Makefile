# evproc: `make test` and `make demo` do all set-up on a fresh machine.
PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
STAMP   = $(VENV)/.installed

.PHONY: test demo bench clean bytecode

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

# evproc's own bytecode, as a regular (non-editable) install has it: with PYTHONDONTWRITEBYTECODE
# set, an editable install would compile its ~17 000 lines again in every run (0.08 s of each
# `evproc detect`)
bytecode: $(STAMP)
	$(PY) -m compileall -q evproc

test: bytecode
	$(PY) -m pytest

bench: bytecode
	$(VENV)/bin/evproc bench

demo: bytecode
	$(VENV)/bin/evproc demo --force

clean:
	rm -rf $(VENV) build *.egg-info
	find evproc tests -name __pycache__ -prune -exec rm -rf {} +
