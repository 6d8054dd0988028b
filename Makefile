# tunnelreport — set-up, tests and demo. `make test` and `make demo` install what they need.
PY      ?= python3
VENV    ?= .venv
UV      := $(shell command -v uv 2>/dev/null)
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.synced

.PHONY: setup test lint demo bench clean

setup: $(STAMP)

# --compile-bytecode: imports stay fast even where PYTHONDONTWRITEBYTECODE is set (open3d pulls in
# plotly/dash: ~1 s of compiling per process otherwise).
$(STAMP): pyproject.toml uv.lock
	@bash scripts/system_deps.sh
	@if ! command -v uv >/dev/null 2>&1; then $(PY) -m pip install --quiet uv; fi
	@uv sync --frozen --compile-bytecode --python $(PY) --quiet
	@touch $(STAMP)

lint: setup
	$(BIN)/ruff check tunnelreport tests benchmarks

test: setup lint
	@bash scripts/test_deps.sh
	$(BIN)/python -m pytest -n 2 --durations=15

demo: setup
	$(BIN)/tunnelreport demo -o demo

bench: setup
	$(BIN)/python benchmarks/sim_speed.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache demo
