"""Several references: does the score-weighted fusion beat the winner? Run:
`.venv/bin/python benchmarks/bench_multiref.py [--objects 2 7 11] [--queries 6]`.

For each procedural object (cogpose.synth.multiview) four references look at it from azimuths 0/90/180/270 deg;
queries circle it at azimuths 25 + 60 k. Every query is estimated against the four references
(:func:`cogpose.multiref.estimate_multi`, shipped checkpoint) and the object pose error of the winner and of the
fused pose is printed per query, then summarised over the queries where at least two references agreed (the only
ones where fusion changes anything). docs/USAGE.md, "Several references", quotes the result.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from cogpose.geometry.transforms import pose_errors
from cogpose.estimator import PoseEstimator
from cogpose.multiref import estimate_multi
from cogpose.synth.multiview import orbit_camera, render_view, table_scene


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--objects", type=int, nargs="+", default=[2, 7, 11])
    ap.add_argument("--queries", type=int, default=6)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    est = PoseEstimator.from_pretrained(device="cpu")
    win, fused, n_fused = [], [], []
    print("| object | query azimuth | scores (ref 0/90/180/270) | winner error deg / mm | fused error deg / mm | fused refs |")
    print("|---|---|---|---|---|---|")
    for obj in args.objects:
        sc = table_scene(obj)
        refs = [render_view(sc, orbit_camera(sc, a, e), f"r{a}", 100 + i)
                for i, (a, e) in enumerate([(0, 45), (90, 35), (180, 50), (270, 40)])]
        for k in range(args.queries):
            az = 25 + 60 * k
            q = render_view(sc, orbit_camera(sc, az, 30 + 5 * (k % 3)), f"q{az}", k)
            m = estimate_multi(est, q, refs, fuse=True)
            ew = tuple(map(float, pose_errors(m.winner_reference.T_query_model, q.pose)))
            ef = tuple(map(float, pose_errors(m.T_query_model, q.pose)))
            win.append(ew)
            fused.append(ef)
            n_fused.append(m.n_fused)
            scores = " / ".join(f"{r.score:.2f}" for r in m.references)
            print(f"| {sc.obj.name} | {az} | {scores} | {ew[0]:.2f} / {ew[1]:.2f} | {ef[0]:.2f} / {ef[1]:.2f} | {m.n_fused} |")
    win, fused, n_fused = np.array(win), np.array(fused), np.array(n_fused)
    sel = n_fused > 1
    print(f"\nwinner within 5 deg: {(win[:, 0] < 5).mean():.2f} of {len(win)} queries")
    if sel.any():
        w, f = win[sel], fused[sel]
        print(f"{sel.sum()} queries with >= 2 agreeing references: median error winner {np.median(w[:, 0]):.2f} deg / "
              f"{np.median(w[:, 1]):.2f} mm, fused {np.median(f[:, 0]):.2f} deg / {np.median(f[:, 1]):.2f} mm; mean "
              f"winner {w[:, 0].mean():.2f} deg / {w[:, 1].mean():.2f} mm, fused {f[:, 0].mean():.2f} deg / "
              f"{f[:, 1].mean():.2f} mm")


if __name__ == "__main__":
    main()
