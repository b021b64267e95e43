# `make run`: set up .venv on a fresh machine and run the default pipeline on CPU.
# `make test`: the same set-up, then every Rust and Python test.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.deps-installed
# Compiled XLA programs are cached here and shared by all test processes.
export BIGRASP_JAX_CACHE ?= $(CURDIR)/.cache/jax

.PHONY: run test build build-test test-rust-build test-rust test-python lint install-cuda device-bundle device-check clean

$(STAMP): requirements-dev.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -r requirements-dev.txt
	touch $(STAMP)

build: $(STAMP)
	$(VENV)/bin/maturin develop --release -q

# `make test` builds with Cargo.toml's quick-build profile (no optimisation, no debug info):
# less than half the release build's time, and the tests run the same code.
TEST_PROFILE := quick-build
build-test: $(STAMP)
	$(VENV)/bin/maturin develop --profile $(TEST_PROFILE) -q

run: build
	$(VENV)/bin/bigrasp-pipeline run pipelines/default.toml

# Compiles the Rust tests; needs no venv, so `make test` runs it beside the pip install.
test-rust-build:
	cargo test --profile $(TEST_PROFILE) --workspace --no-run -q

test-rust: test-rust-build
	cargo test --profile $(TEST_PROFILE) --workspace

# The suite is bound by single-threaded XLA compiles: one worker per core, whole files
# per worker (session fixtures stay shared within a file's tests).
PYTEST_WORKERS ?= $(shell nproc 2>/dev/null || echo 2)
test-python: build-test
	$(PY) -m pytest -q -n $(PYTEST_WORKERS) --dist loadfile --durations=15

# The pip install (network-bound) and the Rust test build (CPU-bound) overlap.
test:
	$(MAKE) -j2 --output-sync=target $(STAMP) test-rust-build
	$(MAKE) build-test test-rust test-python

# Formatting (rustfmt.toml) and clippy, warnings as errors; not part of `make test`.
lint:
	cargo fmt --all -- --check
	cargo clippy --release --workspace --all-targets -q -- -D warnings

# Replace the CPU JAX with CUDA JAX (NVIDIA GPU machines with network access).
install-cuda: build
	$(PY) -m pip install -q "jax[cuda12]==$$($(PY) -c 'import jax; print(jax.__version__)')"

# Wheels for the offline GPU machine (see README, "Running on the GPU machine").
device-bundle: $(STAMP)
	bash scripts/device_bundle.sh

# Before a device call: does .device's wheel match this tree? (A stale one stops the call there.)
device-check:
	@bash scripts/check_device_bundle.sh

clean:
	rm -rf target .cache .device
