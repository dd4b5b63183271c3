# Every install step lives here: CI runs `make test` on a fresh machine.
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
SYSDEPS := /var/lib/mrm-hil-sysdeps

.PHONY: test lint demo install sysdeps bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install -q -e '.[dev]'
	$(BIN)/rerun analytics disable >/dev/null 2>&1 || true
	touch $(STAMP)

install: $(STAMP)

# System packages tests need: Debian chromium (browser test), openssl (throwaway
# TLS certificates). Root only; those tests say loudly when they are missing.
sysdeps:
	@if [ -x /usr/bin/chromium ] && command -v openssl >/dev/null; then echo "chromium, openssl present"; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium openssl >/dev/null) \
	  || echo "WARNING: could not install chromium/openssl: the browser and TLS tests will fail"; \
	else echo "WARNING: not root: chromium/openssl not installed, the browser and TLS tests will fail"; fi

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

test: $(STAMP) sysdeps lint
	$(BIN)/pytest -q

demo: $(STAMP)
	$(BIN)/mrm-hil demo

bench: $(STAMP)
	@for b in bench/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
