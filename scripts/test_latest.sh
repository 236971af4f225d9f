#!/usr/bin/env bash
# `make test-latest`: the fast suite against the newest releases that pyproject.toml allows (torch still ==2.13.0
# CPU), in a throw-away venv in a temporary folder, without requirements.lock. Not part of CI: an upgrade is
# tried on purpose. The tested versions are kept in out/test-latest/requirements.lock, with the difference to the
# current lock; when the suite is green, copying that file over requirements.lock adopts them.
# Extra arguments go to pytest (default: -m "not slow").
set -uo pipefail
cd "$(dirname "$0")/.."
TMP=$(mktemp -d "${TMPDIR:-/tmp}/cogpose-latest.XXXXXX")
trap 'rm -rf "$TMP"' EXIT
OUT=out/test-latest
mkdir -p "$OUT"
COGPOSE_VENV="$TMP/venv" COGPOSE_LOCK= bash scripts/bootstrap.sh || exit 1
bash scripts/lock.sh "$TMP/venv/bin/python" "$OUT/requirements.lock" || exit 1
echo "[test-latest] versions that differ from requirements.lock (< locked, > newest):"
diff <(grep -v '^#' requirements.lock) <(grep -v '^#' "$OUT/requirements.lock") | grep '^[<>]' || echo "  none"
[ $# -gt 0 ] || set -- -m "not slow"
COGPOSE_PYTHON="$TMP/venv/bin/python" bash scripts/run_tests.sh "$@"
rc=$?
if [ $rc -eq 0 ]; then
  echo "[test-latest] green: cp $OUT/requirements.lock requirements.lock adopts these versions (then make test)"
else
  echo "[test-latest] red (exit $rc): keep requirements.lock; the newest set is in $OUT/requirements.lock" >&2
fi
exit $rc
