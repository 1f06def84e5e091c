# Set-up and everyday targets. `make test` and `make demo` work on a fresh clone.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: venv test lint clean install demo bench bench-decode faults soak

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

# The daemon on the simulated exoskeleton (no hardware): PHI at the sim config's LOA (35 %).
demo: $(STAMP)
	$(PY) -m movexd.cli --sim --duration 30 --sim-mode phi

# Timing of the whole pipeline, alone and with movex-live or an LSL inlet attached, and of the
# references (opensourceleg, asyncio.sleep, cyclictest); prints a table and writes
# bench/results.json; then the telemetry writer's and LSL outlet's own costs. Takes ~4 min.
BENCH_S ?= 20
bench: $(STAMP)
	@command -v cyclictest >/dev/null || { echo "installing rt-tests for cyclictest"; \
	  (apt-get install -y -qq rt-tests >/dev/null 2>&1 || \
	   (apt-get update -qq && apt-get install -y -qq rt-tests >/dev/null 2>&1)) || \
	  echo "cyclictest is missing and could not be installed: its row will say so"; }
	@test -x .venv/osl/bin/python || $(PY) tools/bench/run.py --setup-osl || \
	  echo "opensourceleg could not be installed: its row will say so"
	$(PY) tools/bench/run.py --seconds $(BENCH_S)
	$(PY) bench/telemetry_bench.py 9

# Decode cost per UART/CAN frame and per IMU packet, before (merge base with main) and after
# (this tree), timed and counted by callgrind (bench/decode_bench.py; ~5 min).
bench-decode: $(STAMP)
	$(PY) bench/decode_bench.py --callgrind

# The fault-injection matrix on every available link, as deployed (tools/faults/run.py).
faults: $(STAMP)
	$(PY) tools/faults/run.py

# PHI at 500 Hz on the simulators for SOAK_S seconds with LOA/mode changes and a fault a minute.
SOAK_S ?= 600
soak: $(STAMP)
	$(PY) tools/soak/run.py --seconds $(SOAK_S)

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
