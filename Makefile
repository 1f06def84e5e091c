# Set-up and everyday targets. `make test` and `make demo` work on a fresh clone.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: venv test lint clean install

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check movexd firmware_protocol tools tests
	$(VENV)/bin/mypy

# Install onto this system (or DESTDIR=/stage); see tools/install.sh.
install:
	DESTDIR="$(DESTDIR)" PREFIX="$(or $(PREFIX),/usr/local)" bash tools/install.sh

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .hypothesis

# Fuzz campaign: 1e5 inputs per parser (python -m movexd.fuzz --help); a subset runs in `make test`.
.PHONY: fuzz
fuzz: $(STAMP)
	$(PY) -m movexd.fuzz --n 100000
