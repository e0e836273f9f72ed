# Two entry points on a fresh machine: `make demo` and `make test`.
# torch is pinned to the CPU wheel (2.13.0) so no multi-GB CUDA build is pulled.
PYTHON ?= python3
PYTEST_ARGS ?= -q
# test processes (pytest-xdist): every test runs on one torch thread, so two workers use both cores
TEST_WORKERS ?= 2
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: install demo test bench clean

$(BIN)/ltfed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[test,flower,deploy]'
	touch $(BIN)/ltfed

install: $(BIN)/ltfed

demo: install
	$(BIN)/ltfed demo

test: install
	$(BIN)/python -m pytest -n $(TEST_WORKERS) $(PYTEST_ARGS)

bench: install
	$(BIN)/python benchmarks/streaming_latency.py
	$(BIN)/python benchmarks/training_throughput.py
	$(BIN)/python benchmarks/deploy_latency.py
	$(BIN)/python benchmarks/closed_loop.py

clean:
	rm -rf $(VENV) runs .ltfed_cache
