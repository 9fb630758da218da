# Every target sets itself up: a fresh machine needs only python3.11 and make.
PYTHON ?= python3.11
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
# pytest-xdist workers (auto: one per core); a test file stays on one worker, so its module fixtures build once.
TEST_WORKERS ?= auto
BIN := $(VENV)/bin
# Two install stamps: the project with what it runs on (all the demo needs), then the development tools too.
RUNTIME := $(VENV)/.runtime-installed
STAMP := $(VENV)/.installed

.PHONY: demo test lint install browser clean

$(RUNTIME): pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "error: $(PYTHON) not found (set PYTHON=...)"; exit 1; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/python -m pip install --quiet -e .
	touch $(RUNTIME)

$(STAMP): $(RUNTIME)
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

demo: $(RUNTIME)
	$(BIN)/vpnav demo --out runs/demo

test: lint browser
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile

# The page's browser test drives Debian's Chromium: install it where it is missing and apt-get can (as root).
browser:
	@command -v chromium >/dev/null 2>&1 || { command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" -eq 0 ] \
	  && { DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null 2>&1 \
	       || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; }; } \
	  || echo "note: chromium is missing and cannot be installed here (no apt-get, or not root): the browser test skips"; }

lint: $(STAMP)
	$(BIN)/ruff check src tests
	$(BIN)/mypy

clean:
	rm -rf $(VENV) runs .pytest_cache .mypy_cache
