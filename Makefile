# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench venv clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# torch 2.13.0 CPU lies on this machine's disk (PIP_FIND_LINKS); pinning it here keeps pip
# from pulling a multi-GB CUDA build. pyproject.toml itself asks only for torch>=2.11.
$(STAMP): $(BIN)/python pyproject.toml CMakeLists.txt $(wildcard csrc/*.cpp csrc/*.hpp)
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m fastv2c demo

test: $(STAMP)
	$(BIN)/python -m pytest -q tests

# CPU benchmarks -> docs/results/cpu-2core/ and docs/benchmarks.md (slow); `make bench BENCH_ARGS=--quick`
# for smoke runs into build/bench-quick/ (see bench/run_all.py --help).
bench: $(STAMP)
	$(BIN)/python bench/run_all.py $(BENCH_ARGS)

clean:
	rm -rf $(VENV) build
