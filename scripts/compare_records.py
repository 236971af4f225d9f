"""Compare two runs' per-pair records field by field: the max difference per field, non-zero exit on a difference.

    .venv/bin/python scripts/compare_records.py out/wide_before/records/cog.jsonl out/wide_after/records/cog.jsonl
    .venv/bin/python scripts/compare_records.py out/ycbv_before/cog out/ycbv_after/cog     # every *.jsonl / *.json
    .venv/bin/python scripts/compare_records.py a/result.json b/result.json --tol 1e-6

A file is JSON lines (one record per line, matched by ``--key``: the first of ``key`` / ``id`` a record has, else
by line number) or one JSON document (one record). Two folders are compared file by file (the ``*.jsonl`` and
``*.json`` files under both, by relative path). Numbers (also inside lists: matrices, point arrays) count as equal
within ``--tol`` (absolute); strings, booleans and missing entries must match exactly. Fields whose name matches
``--ignore`` (default: timings and other wall-clock measures, and the paths of the run's own output files) are
left out. Prints one line per field (records
compared, max absolute difference) and exits 1 when a record or field differs, 0 when all agree.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path
from typing import Any, Iterator

#: wall-clock measures, and the paths of a run's own output files (they name the run's folder)
DEFAULT_IGNORE = r"(^|_|\.)time(s|_s|_ms)?($|\.|_)|timings|wall_s|seconds|^t_load|^results_csv$|^out(_dir)?$"


def read_records(path: Path, key: str | None) -> dict[str, Any]:
    """``{record key: record}`` of a JSON-lines file or a JSON document (key ``"0"``)."""
    text = path.read_text(encoding="utf-8")
    if path.suffix == ".json":
        return {"0": json.loads(text)}
    out: dict[str, Any] = {}
    for n, line in enumerate(text.splitlines()):
        if not line.strip():
            continue
        rec = json.loads(line)
        names = [key] if key else ["key", "id"]
        k = next((str(rec[c]) for c in names if isinstance(rec, dict) and c in rec), str(n))
        out[k] = rec  # a journal's later record for the same key wins, as its readers do
    return out


def leaves(obj: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """``(field path, value)`` of every leaf; lists of numbers are one leaf (compared element-wise)."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from leaves(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(obj, list) and not _numeric_list(obj):
        for i, v in enumerate(obj):
            yield from leaves(v, f"{prefix}[{i}]")
    else:
        yield prefix, obj


def _numeric_list(x: Any) -> bool:
    if isinstance(x, list):
        return all(_numeric_list(v) for v in x)
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _flat(x: Any) -> list[float]:
    return [float(v) for e in x for v in _flat(e)] if isinstance(x, list) else [float(x)]


def difference(a: Any, b: Any) -> float:
    """Max absolute difference of two leaves (``inf`` when they cannot be compared or differ as non-numbers)."""
    if _numeric_list(a) and _numeric_list(b):
        fa, fb = _flat(a), _flat(b)
        if len(fa) != len(fb):
            return math.inf
        d = 0.0
        for x, y in zip(fa, fb):
            if math.isnan(x) and math.isnan(y):
                continue
            d = max(d, abs(x - y)) if math.isfinite(x) and math.isfinite(y) else (0.0 if x == y else math.inf)
        return d
    return 0.0 if a == b else math.inf


def generic(field: str) -> str:
    """A field path with its list indices removed (``hypotheses[3].score`` -> ``hypotheses[].score``)."""
    return re.sub(r"\[\d+\]", "[]", field)


def compare(a: dict[str, Any], b: dict[str, Any], ignore: re.Pattern) -> tuple[dict[str, tuple[int, float]], list[str]]:
    """Per field ``(records compared, max difference)`` and the problems (missing records / fields)."""
    problems = [f"record {k!r} only in the first" for k in sorted(set(a) - set(b))]
    problems += [f"record {k!r} only in the second" for k in sorted(set(b) - set(a))]
    fields: dict[str, tuple[int, float]] = {}
    for k in sorted(set(a) & set(b)):
        la = {f: v for f, v in leaves(a[k]) if not ignore.search(f)}
        lb = {f: v for f, v in leaves(b[k]) if not ignore.search(f)}
        for f in sorted(set(la) ^ set(lb)):
            problems.append(f"record {k!r}: field {f!r} only in the {'first' if f in la else 'second'}")
        for f in set(la) & set(lb):
            g = generic(f)
            n, d = fields.get(g, (0, 0.0))
            fields[g] = (n + 1, max(d, difference(la[f], lb[f])))
    return fields, problems


def file_pairs(a: Path, b: Path) -> list[tuple[str, Path, Path]]:
    if a.is_file() and b.is_file():
        return [(a.name, a, b)]
    if not (a.is_dir() and b.is_dir()):
        raise SystemExit(f"compare_records: give two files or two folders ({a}, {b})")
    names = sorted({str(p.relative_to(a)) for ext in ("*.jsonl", "*.json") for p in a.rglob(ext)}
                   | {str(p.relative_to(b)) for ext in ("*.jsonl", "*.json") for p in b.rglob(ext)})  # fmt: skip
    return [(n, a / n, b / n) for n in names]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("first", type=Path)
    ap.add_argument("second", type=Path)
    ap.add_argument("--tol", type=float, default=1e-6, help="absolute tolerance of numbers (default 1e-6)")
    ap.add_argument("--key", default=None, help="record key field of JSON lines (default: key, else id)")
    ap.add_argument("--ignore", default=DEFAULT_IGNORE, help="regex of field paths to leave out (default: timings)")
    args = ap.parse_args(argv)
    ignore = re.compile(args.ignore)
    bad = False
    for name, fa, fb in file_pairs(args.first, args.second):
        if not (fa.is_file() and fb.is_file()):
            print(f"{name}: only in the {'first' if fa.is_file() else 'second'} run")
            bad = True
            continue
        fields, problems = compare(read_records(fa, args.key), read_records(fb, args.key), ignore)
        worst = max((d for _, d in fields.values()), default=0.0)
        print(f"{name}: {len(fields)} fields, max difference {worst:.3g}")
        for f, (n, d) in sorted(fields.items()):
            if d > 0:
                print(f"  {f:40s} {n:5d} records  max |diff| {d:.3g}" + ("  > tol" if d > args.tol else ""))
        for p in problems[:20]:
            print(f"  {p}")
        bad = bad or bool(problems) or worst > args.tol
    print("DIFFERENT" if bad else f"identical within {args.tol:g}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
