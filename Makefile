# Two commands: `make demo` and `make test`. Each sets everything up on a fresh Debian machine
# (system packages when root, a .venv, the Rust extension in release mode) and is quick the
# second time: every step is guarded by a stamp file that depends on what it installs from.

SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
STAMPS := $(VENV)/.stamps
PYTHON ?= python3
RUST_SOURCES := $(shell find crates -name '*.rs' -o -name 'Cargo.toml' -o -name '*.urdf') Cargo.toml $(wildcard Cargo.lock)
# cargo test and maturin then share one release build of the dependencies.
export PYO3_PYTHON := $(abspath $(PY))

.PHONY: demo test build setup lint bench clean wheel-check

demo: build
	$(PY) -m clfd.cli demo

# pytest's temporary files (checkpoints, data sets: ~3 GB a run) go to a folder removed after
# the run: by default pytest keeps the last three runs in /tmp, which once filled a disk.
test: build lint
	cargo test --workspace --release
	$(PY) -m mypy.stubtest clfd._native
	tmp=$$(mktemp -d) && { $(PY) -m pytest --basetemp=$$tmp; status=$$?; rm -rf $$tmp; exit $$status; }
	$(MAKE) wheel-check

# The release wheel installed in a fresh venv, used from another directory (scripts/check-wheel.sh).
wheel-check: setup
	VENV=$(VENV) bash scripts/check-wheel.sh

build: setup $(STAMPS)/native

setup: $(STAMPS)/system $(STAMPS)/python

lint: setup
	cargo fmt --all --check
	cargo clippy --workspace --release --all-targets -- -D warnings
	$(VENV)/bin/ruff check python tests
	$(VENV)/bin/ruff format --check python tests

bench: build
	$(PY) -m clfd.bench.metrics

$(STAMPS)/system: scripts/install-system-deps.sh
	bash scripts/install-system-deps.sh
	mkdir -p $(STAMPS) && touch $@

$(STAMPS)/python: pyproject.toml $(STAMPS)/system
	[ -x $(PY) ] || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -c 'import tomllib; p = tomllib.load(open("pyproject.toml", "rb"))["project"]; \
	  print("\n".join(p["dependencies"] + p["optional-dependencies"]["dev"]))' > $(VENV)/requirements.txt
	$(PY) -m pip install -q -r $(VENV)/requirements.txt
	touch $@

$(STAMPS)/native: $(RUST_SOURCES) pyproject.toml $(STAMPS)/python
	VIRTUAL_ENV=$(abspath $(VENV)) $(VENV)/bin/maturin develop --release --quiet
	touch $@

clean:
	rm -rf $(VENV) target
