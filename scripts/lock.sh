#!/usr/bin/env bash
# Writes a lock: every package of a (green) venv at its exact version, pip / setuptools included, cogpose itself
# left out. `make lock` runs it on .venv; `make test-latest` on its throw-away venv.
# Usage: scripts/lock.sh [PYTHON] [OUT]    (defaults: .venv/bin/python requirements.lock)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${1:-.venv/bin/python}
OUT=${2:-requirements.lock}
pyver=$("$PY" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
tmp=$(mktemp)
{
  echo "# Exact versions of everything scripts/bootstrap.sh installs; the bootstrap uses it as pip constraints (-c)."
  echo "# Written by \`make lock\` (scripts/lock.sh) from an environment whose fast suite passed (Python $pyver)."
  echo "# Do not edit by hand: upgrade on purpose with \`make test-latest\` (README, \"Two commands\")."
  "$PY" -m pip freeze --all --exclude-editable --exclude cogpose 2>/dev/null | grep -v '^#' | LC_ALL=C sort -f
} > "$tmp"
if grep -v '^#' "$tmp" | grep -qv '=='; then
  echo "[lock] not an exact version (a direct URL or local install?):" >&2
  grep -v '^#' "$tmp" | grep -v '==' >&2
  rm -f "$tmp"
  exit 1
fi
mv "$tmp" "$OUT"
echo "[lock] wrote $OUT: $(grep -vc '^#' "$OUT") packages from $PY"
