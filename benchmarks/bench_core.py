"""CPU timings of the numerical core. Run: `.venv/bin/python benchmarks/bench_core.py`.

Prints a markdown table: Sinkhorn (B=32, N=M=1024, T=2), the Eq. (2) kernel build, the weighted Umeyama solve
(joint, 2N points), and FPS 20k -> 256. Median of several repeats after a warm-up.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from cogpose.geometry.alignment import joint_umeyama, weighted_umeyama
from cogpose.geometry.pointcloud import farthest_point_sample
from cogpose.matching import affinity_log_kernel, log_sinkhorn, normalized_marginals, soft_correspondence


def timeit(fn, repeats: int) -> float:
    fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts) * 1000


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    g = torch.Generator().manual_seed(0)
    B, N, dg, ds = 32, 1024, 256, 64
    Gp, Gq = torch.randn(B, N, dg, generator=g), torch.randn(B, N, dg, generator=g)
    Sp, Sq = torch.randn(B, N, ds, generator=g), torch.randn(B, N, ds, generator=g)
    c_p, c_q = torch.rand(B, N, generator=g), torch.rand(B, N, generator=g)
    log_K = affinity_log_kernel(Gp, Gq, Sp, Sq)
    w_p, w_q = normalized_marginals(c_p), normalized_marginals(c_q)
    P, Q = torch.randn(B, N, 3, generator=g), torch.randn(B, N, 3, generator=g)
    corr = soft_correspondence(log_K, c_p, c_q)
    big = torch.randn(1, 20000, 3, generator=g)
    rows = []
    with torch.no_grad():
        rows.append(("kernel Eq.(2) (B=32, N=M=1024, d_g=256, d_s=64)", timeit(lambda: affinity_log_kernel(Gp, Gq, Sp, Sq), args.repeats)))
        rows.append(("log-Sinkhorn (B=32, N=M=1024, T=2)", timeit(lambda: log_sinkhorn(log_K, w_p, w_q, 2), args.repeats)))
        rows.append(("confidence OT + row-normalised M_pq, M_qp (B=32, T=2)", timeit(lambda: soft_correspondence(log_K, c_p, c_q), args.repeats)))
        rows.append(("joint weighted Umeyama (B=32, 2x1024 pts, incl. M@Q)", timeit(lambda: joint_umeyama(P, Q, corr.M_pq, corr.M_qp, corr.w_p, corr.w_q), args.repeats)))
        rows.append(("weighted Umeyama only (B=32, 2048 pts)", timeit(lambda: weighted_umeyama(torch.cat([P, P], 1), torch.cat([Q, Q], 1), torch.cat([w_p, w_q], 1)), args.repeats)))
        rows.append(("FPS 20k -> 256 (B=1)", timeit(lambda: farthest_point_sample(big, 256), args.repeats)))
    print(f"torch {torch.__version__}, threads={torch.get_num_threads()}")
    print("| operation | CPU time (ms, median) |")
    print("|---|---|")
    for name, ms in rows:
        print(f"| {name} | {ms:.1f} |")


if __name__ == "__main__":
    main()
