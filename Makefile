# ARCS developer entry points.  `make demo` and `make test` work on a fresh
# machine: they create .venv, install ARCS into it, and check the one system
# library open3d needs (libusb-1.0-0), installing it when run as root.

PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
ARCS    := $(BIN)/arcs
SAMPLE  := data/sample/tunnel-apb
DEMO    := build/demo
# numba compiles the pipeline's kernels on first use (about 25 s of CPU) and caches
# them beside their modules; the demo compiles them before its timed run,
# again only when a file with kernels changed.
KERNELS := $(shell grep -rl --include="*.py" numba arcs/pipeline arcs/io 2>/dev/null)
WARM    := $(VENV)/.kernels-compiled

.PHONY: demo test fuzz bench lint sysdeps clean help

help:
	@echo "make demo   simulate-free demo on the sample session: process, report, print clearances"
	@echo "make test   run the test suite (with 10,000 fuzzed reader inputs)"
	@echo "make fuzz   fuzz every reader with FUZZ_N inputs (default 500000), new seed; failures saved to tests/io/fuzz_corpus"
	@echo "make bench  benchmarks (decode, mixed pixels, the default arcs process with report/PDF/models, arcs report per structure) with baselines side by side"
	@echo "make lint   ruff"

sysdeps:
	@if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then :; \
	elif [ "$$(id -u)" = "0" ]; then \
	  echo "installing libusb-1.0-0 (needed by open3d)"; \
	  (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null || \
	    { echo "could not install libusb-1.0-0: run 'apt-get install libusb-1.0-0'"; exit 1; }; \
	else \
	  echo "open3d needs the system library libusb-1.0-0: run 'sudo apt-get install libusb-1.0-0' and try again"; \
	  exit 1; \
	fi

$(STAMP): pyproject.toml
	@[ -x $(BIN)/python ] || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test]'
	@touch $(STAMP)

$(WARM): $(STAMP) $(KERNELS)
	@echo "compiling the numba kernels (once after an install or a change; about 25 s of CPU)"
	@rm -rf build/warmup && mkdir -p build
	@$(ARCS) process $(SAMPLE) --out build/warmup --no-pdf >build/warmup.log 2>&1 || \
	  { cat build/warmup.log; exit 1; }
	@rm -rf build/warmup build/warmup.log
	@touch $(WARM)

demo: sysdeps $(WARM)
	@bash scripts/demo.sh $(ARCS) $(SAMPLE) $(DEMO)

test: sysdeps $(STAMP)
	$(BIN)/python -m pytest -q

FUZZ_N ?= 500000
fuzz: sysdeps $(STAMP)
	$(BIN)/python -m tests.io.fuzz --n $(FUZZ_N) --save

bench: sysdeps $(STAMP)
	$(BIN)/python -m bench

lint: $(STAMP)
	$(BIN)/ruff check arcs drivers tests bench

clean:
	rm -rf build .pytest_cache
