"""Soak: thousands of estimates in one process, resident memory sampled as they run; it must stay flat.

    .venv/bin/python benchmarks/soak.py --estimates 1000 --track 1000 --out out/soak.jsonl

Runs ``--estimates`` :meth:`PoseEstimator.estimate` calls (the shipped checkpoint, the default pipeline) on four
rendered pairs of a textured ellipsoid in turn (``bench_inference.render_view``), then tracks ``--track`` frames
of a slowly turning ellipsoid against one reference (:meth:`PoseEstimator.track`, frames made one at a time).
Every ``--every`` calls the resident set size (``/proc/self/statm``) is printed and appended to ``--out`` (JSON
lines, so a stopped soak keeps its samples). After the warm-up of each phase (allocator pools, caches and lazy
imports settle: ``--warmup`` calls, by default the first half of the phase), the growth to the phase's last sample
must stay under ``--max-growth-mib``, else the exit status is 1. Half, not a fixed count: tracking settles more
slowly than single estimates (its re-initialisations allocate the larger buffers now and then; measured
2026-12-18: 358 MiB after 100 tracked frames, 456 MiB from frame 500 to frame 1000 within 0.3 MiB), while a
leak grows through the second half as through the first (the frames that kept their results: +195 MiB from
frame 500 to 1000). ``--tiny``: a random tiny network, geometry only, 256 / 64 points (the test's quick run).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from pathlib import Path

import numpy as np

from bench_inference import render_view, rot
from cogpose.io import open_append


def rss_mib() -> float:
    """Resident set size now (MiB)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:  # no /proc: the peak is the closest
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def build(tiny: bool, threads: int):
    import torch

    if threads:
        torch.set_num_threads(threads)
    from cogpose.estimator import PoseEstimator

    if not tiny:
        return PoseEstimator.from_pretrained()
    from cogpose.model import COG

    torch.manual_seed(0)
    conf = {"feat_dim": 0, "hidden_dim": 32, "num_heads": 2, "embedding": {"dim": 16}, "local_k": 8,
            "coarse": {"num_blocks": 1}, "fine": {"num_blocks": 1}, "semantic": {"dim": 8}}  # fmt: skip
    return PoseEstimator(COG(conf), n_fine=256, n_coarse=64)


class Sampler:
    """RSS samples of one phase, printed and appended to a JSON-lines file."""

    def __init__(self, out: Path | None, every: int):
        self.out, self.every, self.rows = out, max(1, int(every)), []
        self.t0 = time.perf_counter()

    def __call__(self, phase: str, n: int, force: bool = False) -> None:
        if n % self.every and not force:
            return
        row = {"phase": phase, "calls": n, "rss_mib": round(rss_mib(), 1), "s": round(time.perf_counter() - self.t0, 1)}
        self.rows.append(row)
        print(f"{phase:9} {n:6d} calls  RSS {row['rss_mib']:8.1f} MiB  {row['s']:8.1f} s", flush=True)
        if self.out is not None:
            with open_append(self.out) as fh:
                fh.write(json.dumps(row) + "\n")

    def growth(self, phase: str, warmup: int) -> float | None:
        """RSS of the phase's last sample minus its first sample at or after ``warmup`` calls (MiB)."""
        rows = [r for r in self.rows if r["phase"] == phase and r["calls"] >= warmup]
        return None if len(rows) < 2 else rows[-1]["rss_mib"] - rows[0]["rss_mib"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--estimates", type=int, default=1000)
    ap.add_argument("--track", type=int, default=1000, help="frames tracked after the estimates")
    ap.add_argument("--every", type=int, default=100, help="calls between RSS samples")
    ap.add_argument("--warmup", type=int, default=None,
                    help="calls of each phase before the growth is measured (default: half of the phase)")
    ap.add_argument("--max-growth-mib", type=float, default=64.0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--tiny", action="store_true", help="a random tiny network (quick runs)")
    ap.add_argument("--out", default=None, help="append the samples here (JSON lines)")
    args = ap.parse_args(argv)
    out = None if args.out is None else Path(args.out)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
    est = build(args.tiny, args.threads)
    sample = Sampler(out, args.every)
    queries = [render_view(rot("y", a) @ rot("x", 10), np.array([10.0, -5.0, 600.0])) for a in (10, 25, 40, 55)]
    ref = render_view(rot("z", 40), np.array([-15.0, 8.0, 650.0]))
    sample("start", 0, force=True)
    for n in range(1, args.estimates + 1):
        est.estimate(queries[n % len(queries)], ref)
        sample("estimate", n, force=n == args.estimates)

    def frames():
        for k in range(args.track):
            yield render_view(rot("y", 20 + 10 * np.sin(k / 15)) @ rot("x", 10), np.array([10.0, -5.0, 600.0]))

    done = [0]

    def on_frame(view, fe) -> None:
        done[0] += 1
        sample("track", done[0], force=done[0] == args.track)

    if args.track:
        est.track(frames(), ref, on_frame=on_frame)
    worst = 0.0
    for phase, count in (("estimate", args.estimates), ("track", args.track)):
        warm = count // 2 if args.warmup is None else args.warmup
        g = sample.growth(phase, min(warm, max(count - 1, 0)))
        if g is not None:
            print(f"{phase}: RSS growth after {warm} calls: {g:+.1f} MiB over {count} calls")
            worst = max(worst, g)
    print(f"max growth {worst:+.1f} MiB (limit {args.max_growth_mib:.0f} MiB)")
    return 0 if worst <= args.max_growth_mib else 1


if __name__ == "__main__":
    raise SystemExit(main())
