# Every install step lives here: CI runs `make test` on a fresh machine.
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
SYSDEPS := /var/lib/mrm-hil-sysdeps

.PHONY: test lint demo install sysdeps bench clean systemd-units

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install -q -e '.[dev,sim,dashboard]'
	$(BIN)/rerun analytics disable >/dev/null 2>&1 || true
	touch $(STAMP)

install: $(STAMP)

# System packages tests need: Debian chromium (browser test), openssl (throwaway TLS
# certificates), systemd (systemd-analyze verifies the units), util-linux (setpriv drops
# CAP_SYS_NICE for the real-time fallback test). Root only; those tests fail loudly without them.
sysdeps:
	@if [ -x /usr/bin/chromium ] && command -v openssl >/dev/null && command -v systemd-analyze >/dev/null \
	    && command -v setpriv >/dev/null; then echo "chromium, openssl, systemd-analyze, setpriv present"; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium openssl systemd \
	    util-linux >/dev/null) \
	  || echo "WARNING: could not install chromium/openssl/systemd: their tests will fail"; \
	else echo "WARNING: not root: chromium/openssl/systemd not installed, their tests will fail"; fi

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

# The hub, emulator and daemon as systemd services for this checkout and user (docs/realtime.md).
systemd-units: $(STAMP)
	@mkdir -p out/systemd
	@for u in config/systemd/*.service; do \
	  sed -e "s|@ROOT@|$(CURDIR)|g" -e "s|@USER@|$$(id -un)|g" $$u > out/systemd/$$(basename $$u); done
	@echo "rendered out/systemd/*.service; install with:"
	@echo "  sudo cp out/systemd/*.service /etc/systemd/system/ && sudo systemctl daemon-reload"
	@echo "  sudo systemctl enable --now mrm-hil-bus mrm-hil-emulate mrm-hil-daemon"

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
