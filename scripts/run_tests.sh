#!/usr/bin/env bash
# Runs pytest from the project venv (COGPOSE_PYTHON names another interpreter, as `make test-latest` does).
# pytest exits 5 when no test was collected: that is a failure here (a suite that runs nothing must not look green).
set -uo pipefail
cd "$(dirname "$0")/.."
"${COGPOSE_PYTHON:-.venv/bin/python}" -m pytest -q "$@"
rc=$?
if [ $rc -eq 5 ]; then echo "run_tests: no tests were collected" >&2; exit 1; fi
exit $rc
