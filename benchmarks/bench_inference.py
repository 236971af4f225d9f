"""Per-pair COG inference time and peak memory. Run: `.venv/bin/python benchmarks/bench_inference.py`.

One pair = two 640 x 480 RGB-D views of a textured ellipsoid (~170 x 120 px on screen, rendered here by ray
casting; ``--views Q R`` uses two :meth:`RGBDView.from_folder` folders instead) through
:meth:`cogpose.estimator.PoseEstimator.estimate` with the default backbone (``xfeat_mnv2``), 1024 / 256
points. The stages are the estimator's own timings: ``preprocess`` (back-projection, sampling, FPS, crops),
``features`` (backbone on both crops), ``coarse`` and ``fine`` (network + OT + Umeyama), ``post`` (the default
pipeline's hypotheses, verification and ICP polish; 0 with ``--pipeline paper``); on CUDA every stage
boundary is synchronised. Each configuration runs in a fresh child process so its peak RSS is its own
(``ru_maxrss``; the RSS after imports and model construction is shown as "base"). ``--batch-sizes 1 8 32``
(default) adds pairs per second of ``estimate_batch`` at each batch size. On CUDA the peak allocated GPU memory
is given, and the device -> host copies of one estimate (torch.profiler), which would show a stage computing on the
CPU. The prepared GPU check, for a machine with one:

    .venv/bin/python benchmarks/bench_inference.py --device cuda --configs shipped --bop-pair ../shared/data/ycbv_real 0

(``tests/test_bench_inference.py`` runs the same script on the CPU.)

Configurations: ``default`` (the paper-sized network, :data:`cogpose.model.default_conf`), ``small``
(:data:`cogpose.model.small_conf`), ``shipped`` (the packaged checkpoint, when present). Weights are random
for ``default`` / ``small`` (the compute is the same). Targets: CPU <= 1.0 s per pair and <= 2 GiB
peak RSS; GPU <= 50 ms per pair unbatched and >= 100 pairs/s batched. Medians and minima are reported:
timings on a shared machine are inflated by other processes.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import resource
import statistics
import time

STAGES = ("preprocess", "features", "coarse", "fine", "post", "total")


def _rss_mib() -> float:
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def render_view(R_obj, t_obj, H: int = 480, W: int = 640):
    """Ray-cast a textured ellipsoid (axes 60/45/35 mm) into a 640 x 480 RGBDView (mm)."""
    import numpy as np

    from cogpose.data.views import RGBDView

    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    axes = np.array([60.0, 45.0, 35.0])
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], -1)
    d_o = (rays @ R_obj) / axes
    o_o = (-R_obj.T @ t_obj) / axes
    a, b, c = (d_o**2).sum(-1), 2 * (d_o * o_o).sum(-1), (o_o**2).sum() - 1
    disc = b * b - 4 * a * c
    hit = disc > 0
    s = np.where(hit, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), 0)
    y = (s[..., None] * d_o + o_o) * axes
    rgb = np.stack([128 + 100 * np.sin(y[..., 0] / 9), 128 + 100 * np.cos(y[..., 1] / 7), 128 + 100 * np.sin(y[..., 2] / 5)], -1)
    rgb = np.where(hit[..., None], rgb, 40).astype(np.uint8)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = R_obj, t_obj
    return RGBDView(rgb=rgb, depth=np.where(hit, s, 0).astype(np.float32), K=K, mask=hit, pose=pose, obj_id=1, name="bench")


def rot(axis: str, deg: float):
    """Rotation by ``deg`` about the camera's ``"x"``, ``"y"`` or ``"z"`` axis ``[3, 3]``."""
    import numpy as np

    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def _views(paths, bop_pair=None):
    import numpy as np

    if bop_pair:  # (root, index): a cross-scene pair of a BOP dataset, views read before timing
        from cogpose.eval.wide import cross_scene_pairs

        p = cross_scene_pairs(bop_pair[0])[int(bop_pair[1])]
        q, r = p["query"], p["reference"]
        for v in (q, r):
            _ = v.rgb, v.depth, v.mask
        return q, r
    if paths:
        from cogpose.data.views import RGBDView

        return RGBDView.from_folder(paths[0]), RGBDView.from_folder(paths[1])

    return render_view(rot("y", 25) @ rot("x", 10), np.array([10.0, -5.0, 600.0])), render_view(
        rot("z", 40), np.array([-15.0, 8.0, 650.0])
    )


#: (label, file name, function) of the profile: seconds per pair inside each (cumulative, cProfile)
PROFILE_PARTS = (
    ("preprocess: sampling, FPS, crops", "sampling.py", "make_pair_sample"),
    ("preprocess: dense clouds", "post.py", "dense_clouds"),
    ("preprocess: view checks", "validation.py", "check_view"),
    ("backbone", "features/common.py", "forward"),
    ("post: hypotheses", "post.py", "hypotheses"),
    ("post:   from the plans (RANSAC)", "hypotheses.py", "plan_hypotheses"),
    ("post:   FPFH", "hypotheses.py", "fpfh_hypotheses"),
    ("post: verification", "post.py", "verify"),
    ("post: polish (ICP)", "post.py", "polish"),
    ("post: turned copies", "post.py", "turned_copies"),
    ("post: second fine pass + its verification", "estimator.py", "_refine_winner"),
    ("post: normals", "icp.py", "estimate_normals"),
    ("post: free-space maps", "hypotheses.py", "nearest_surface"),
    ("all scoring (score_hypotheses)", "hypotheses.py", "score_hypotheses"),
    ("result (evidence, ambiguity)", "result.py", "results_from_outputs"),
    ("estimate", "estimator.py", "estimate"),
)


def profile_pair(est, q, r, repeats: int) -> list[tuple[str, float]]:
    """Seconds per pair spent inside each of :data:`PROFILE_PARTS` over ``repeats`` estimates (cProfile; its
    overhead inflates call-heavy parts a little)."""
    import cProfile
    import pstats

    prof = cProfile.Profile()
    prof.enable()
    for _ in range(repeats):
        est.estimate(q, r)
    prof.disable()
    stats = pstats.Stats(prof).stats  # {(file, line, func): (cc, nc, tt, ct, callers)}
    rows = []
    for label, fname, func in PROFILE_PARTS:
        ct = sum(v[3] for k, v in stats.items() if k[0].endswith(fname) and k[2] == func)
        rows.append((label, ct / repeats))
    return rows


def _pairs_per_second(est, q, r, batch_size: int, n_pairs: int, device: str) -> float:
    """Pairs per second of :meth:`PoseEstimator.estimate_batch` at ``batch_size`` over ``max(n_pairs,
    batch_size)`` pairs (one warm-up batch first)."""
    import torch

    n = max(int(n_pairs), int(batch_size))
    pairs = [(q, r)] * n
    est.estimate_batch(pairs[:batch_size], batch_size=batch_size)  # warm-up at this batch size
    if device == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    est.estimate_batch(pairs, batch_size=batch_size)
    if device == "cuda":
        torch.cuda.synchronize()
    return n / (time.perf_counter() - t0)


def _device_to_host_copies(est, q, r) -> dict:
    """Device -> host copies during one estimate on a GPU (torch.profiler's memcpy events): what the pipeline
    brings back to the CPU after the network (results, a few scalars), so that a stage that silently computes
    on the CPU shows as many copies or megabytes."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        est.estimate(q, r)
    return {"count": sum(1 for ev in prof.events() if "DtoH" in ev.name or "Device -> Host" in ev.name)}


def _child(config: str, device: str, opts: dict, queue) -> None:
    import torch

    if opts["threads"]:
        torch.set_num_threads(opts["threads"])
    from cogpose.estimator import PoseEstimator
    from cogpose.features import build_backbone
    from cogpose.model import COG, default_conf, small_conf

    from cogpose.commands.eval import parse_options

    name, _, rest = config.partition(":")  # "shipped:early_exit=0,polish=false": post-processing overrides
    post = parse_options([item for item in rest.split(",") if item])
    try:
        if name == "shipped":
            est = PoseEstimator.from_pretrained(device=device, pipeline=opts["pipeline"], post=post)
        else:
            bb = build_backbone(opts["backbone"])
            conf = dict(default_conf if name == "default" else small_conf, feat_dim=bb.dim)
            torch.manual_seed(0)
            est = PoseEstimator(COG(conf), bb, device=device, pipeline=opts["pipeline"], post=post)
        q, r = _views(opts["views"], opts.get("bop_pair"))
        n_params = sum(p.numel() for p in est.model.parameters())
        base = _rss_mib()
        if device == "cuda":
            torch.cuda.reset_peak_memory_stats()
        for _ in range(opts["warmup"]):
            est.estimate(q, r)
        rows = [est.estimate(q, r).timings for _ in range(opts["repeats"])]
        for t in rows:
            t.setdefault("post", 0.0)
        out = {
            "config": config,
            "device": device,
            "params": n_params,
            "base_mib": base,
            "peak_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "median": {k: statistics.median(t[k] for t in rows) for k in STAGES},
            "min": {k: min(t[k] for t in rows) for k in STAGES},
        }
        if device == "cuda":
            out["gpu_peak_mib"] = torch.cuda.max_memory_allocated() / 2**20
            out["host_copies"] = _device_to_host_copies(est, q, r)
        out["batched"] = {bs: _pairs_per_second(est, q, r, bs, opts["batch_pairs"], device)
                          for bs in opts["batch_sizes"]}  # fmt: skip
        if opts.get("profile"):
            out["profile"] = profile_pair(est, q, r, opts["repeats"])
        queue.put(out)
    except Exception as exc:  # report any failure of this configuration as a table row
        queue.put({"config": config, "device": device, "error": f"{type(exc).__name__}: {exc}"})


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", nargs="+", default=["small", "default", "shipped"],
                    help="small, default (random weights), shipped; NAME:KEY=VALUE,... adds post-processing options "
                         "(e.g. shipped:early_exit=0)")
    ap.add_argument("--devices", "--device", nargs="+", default=None, help="default: cpu, plus cuda when available")
    ap.add_argument("--backbone", default="xfeat_mnv2")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch default)")
    ap.add_argument("--batch-sizes", type=int, nargs="*", default=[1, 8, 32],
                    help="pairs per estimate_batch call for the pairs/s columns (none: skip)")
    ap.add_argument("--batch-pairs", type=int, default=32, help="pairs timed at each batch size (at least one batch)")
    ap.add_argument("--views", nargs=2, default=None, metavar=("QUERY_DIR", "REFERENCE_DIR"))
    ap.add_argument("--pipeline", choices=["full", "paper"], default="full", help="estimator pipeline")
    ap.add_argument("--bop-pair", nargs=2, default=None, metavar=("BOP_ROOT", "INDEX"),
                    help="time the INDEX-th cross-scene pair of a BOP dataset (e.g. ../shared/data/ycbv_real 0)")
    ap.add_argument("--profile", action="store_true", help="also print where the time goes, stage by stage")
    args = ap.parse_args(argv)
    import torch

    devices = args.devices or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    opts = {
        "backbone": args.backbone, "repeats": args.repeats, "warmup": args.warmup, "threads": args.threads,
        "batch_sizes": args.batch_sizes, "batch_pairs": args.batch_pairs, "views": args.views, "pipeline": args.pipeline, "bop_pair": args.bop_pair,
        "profile": args.profile,
    }  # fmt: skip
    ctx = mp.get_context("spawn")
    results = []
    for device in devices:
        for config in args.configs:
            q = ctx.Queue()
            p = ctx.Process(target=_child, args=(config, device, opts, q))
            p.start()
            res = q.get()
            p.join()
            results.append(res)
            print(f"done: {config} on {device}", flush=True)

    cpu_name = ""
    try:
        with open("/proc/cpuinfo") as fh:
            cpu_name = next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), "")
    except OSError:
        pass
    print(f"\nCOG inference per pair, 640x480, backbone {args.backbone}, 1024/256 points; CPU: {cpu_name} "
          f"({os.cpu_count()} cores, torch threads {args.threads or torch.get_num_threads()}); "
          f"{'GPU: ' + torch.cuda.get_device_name() if torch.cuda.is_available() else 'no GPU'}")
    head = f"{'config':8} {'device':6} {'params':>9} " + " ".join(f"{s:>10}" for s in STAGES)
    head += f" {'min total':>10} {'RSS base':>9} {'RSS peak':>9} {'GPU peak':>9}"
    head += "".join(f" {'batch ' + str(bs):>10}" for bs in args.batch_sizes)
    print(head)
    print("-" * len(head))
    for r in results:
        if "error" in r:
            print(f"{r['config']:8} {r['device']:6} skipped: {r['error']}")
            continue
        ms = " ".join(f"{1000 * r['median'][s]:8.1f}ms" for s in STAGES)
        gpu = f"{r['gpu_peak_mib']:7.0f}Mi" if "gpu_peak_mib" in r else f"{'-':>9}"
        bat = "".join(f" {r['batched'][bs]:6.2f}/s  " for bs in args.batch_sizes)
        print(
            f"{r['config']:8} {r['device']:6} {r['params']:9d} {ms} {1000 * r['min']['total']:8.1f}ms "
            f"{r['base_mib']:7.0f}Mi {r['peak_mib']:7.0f}Mi {gpu}{bat}"
        )
        if "host_copies" in r:
            print(f"{'':16} device -> host copies in one estimate: {r['host_copies']['count']}")
    if args.batch_sizes:
        print("batch N: pairs per second of estimate_batch at N pairs per call (network batched, the "
              "post-processing of a batch's pairs in PostConfig.workers threads)")
    for r in results:
        if r.get("profile"):
            print(f"\nprofile, {r['config']} on {r['device']} (seconds per pair inside each part; parts nest):")
            for label, sec in r["profile"]:
                print(f"  {label:46} {1000 * sec:8.1f} ms")
    print("\ntargets: CPU total <= 1000 ms, RSS peak <= 2048 MiB; GPU total <= 50 ms, batched >= 100 pairs/s")
    return 1 if any("error" in r for r in results) else 0


if __name__ == "__main__":
    raise SystemExit(main())
