# The two commands that do everything (each creates and fills ./.venv on first use):
#   make demo   - install, then run the project's main job (cogpose demo)
#   make test   - install, then run the fast test suite (what CI runs)
# The install takes the exact versions of requirements.lock. Upgrades on purpose (README, "Two commands"):
#   make test-latest - the fast suite in a throw-away venv with the newest releases (no lock; not part of CI)
#   make lock        - rewrite requirements.lock from the current (green) .venv
PY := .venv/bin/python
PYTEST_ARGS ?= -m "not slow"

.PHONY: demo test test-all test-latest lock bench install clean

install:
	@bash scripts/bootstrap.sh

demo: install
	@if $(PY) -c "import cogpose.commands.demo" 2>/dev/null; then \
		$(PY) -m cogpose demo --out out/demo; \
	else \
		$(PY) -m cogpose selfcheck; \
	fi

test: install
	@bash scripts/run_tests.sh $(PYTEST_ARGS)

test-all: install
	@bash scripts/run_tests.sh

test-latest:
	@bash scripts/test_latest.sh $(PYTEST_ARGS)

lock:
	@bash scripts/lock.sh $(PY) requirements.lock

bench: install
	$(PY) benchmarks/bench_core.py

clean:
	rm -rf .venv build dist src/*.egg-info .pytest_cache out
