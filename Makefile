# The project's fixed verbs. `make demo` and `make test` each set up everything they need on a fresh machine.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp

.PHONY: install services browser demo test lint bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# torch first, pinned: an unpinned torch would pull a multi-GB CUDA build.
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e ".[core,service,worker,dev]"
	touch $(STAMP)

install: $(STAMP)

# The whole story through the embedded service: serve, key, upload, train, delete, certificate, audit check.
demo: install
	$(BIN)/rff service-demo --out runs/service-demo

# The service tests use the real PostgreSQL (127.0.0.1:5432) and Redis (127.0.0.1:6379); start them if down.
services:
	bash .ci/services.sh

# Debian's chromium for the dashboard's browser tests (installed with apt-get when missing; never a download).
browser:
	bash .ci/browser.sh

test: install services browser
	$(BIN)/python -m pytest -q

lint: install
	$(BIN)/ruff check .

bench: install
	$(BIN)/python benchmarks/train_throughput.py
	$(BIN)/python benchmarks/unlearn_speed.py
	$(BIN)/python benchmarks/api_load.py
	$(BIN)/python benchmarks/poll_load.py
	$(BIN)/python benchmarks/dashboard_load.py

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
