"""The detector's table on a BOP dataset: find each query instance from its protocol reference alone.

For every pair of the single-reference protocol (:func:`cogpose.data.pairs.make_pairs`, seed 0: one reference
instance from another image per query target) the query *image* is searched for the reference's object with
:class:`cogpose.detect.Detector` and the detections are compared with the query's visible GT mask:

* top-1 IoU (mean), the share of targets whose top-1 IoU >= 0.5, recall in the top 3 (any of the three best
  detections at IoU >= 0.5), and the time per detection call (one query image against one reference): wall
  clock and this process's CPU time (one thread: the wall time of a quiet machine).

    OMP_NUM_THREADS=1 python benchmarks/bench_detect.py --dataset ../shared/data/ycbv_real
    python benchmarks/bench_detect.py --calibrate          # the "not found" threshold on rendered scenes

``--calibrate`` renders scenes (:func:`cogpose.detect.synthetic.table_objects_scene`) with the target present
and absent, prints the best-score distributions and the threshold they give (the midpoint between the 95th
percentile of the best score when absent and the 5th percentile of the true detection's score when present).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def bench_dataset(dataset: str, limit: int | None, conf: dict, out: str | None) -> dict:
    import torch
    from tqdm import tqdm

    from cogpose.data.bop import BopDataset
    from cogpose.data.detections import mask_iou
    from cogpose.data.pairs import make_pairs
    from cogpose.detect import Detector

    torch.set_num_threads(1)
    ds = BopDataset(dataset)
    pairs = make_pairs(ds, progress=False).pairs[:limit]
    det = Detector(conf)
    det.backbone  # built once, outside the timings
    rows = []
    for p in tqdm(pairs, desc="detect", unit="target"):
        q, r = p.query, p.reference
        scene = ds.view(q.scene_id, q.im_id, q.gt_id)
        ref = ds.view(r.scene_id, r.im_id, r.gt_id)
        t0, c0 = time.perf_counter(), time.process_time()
        dets = det.detect(scene, ref, top_k=3)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
        gt = ds.load_mask(q.scene_id, q.im_id, q.gt_id, visib=True)
        ious = [mask_iou(d.mask(gt.shape), gt) for d in dets]
        rows.append({"query": q.to_json(), "reference": r.to_json(), "obj_id": int(q.obj_id),
                     "top1_iou": ious[0] if ious else 0.0, "top3_best_iou": max(ious) if ious else 0.0,
                     "score": dets[0].score if dets else 0.0, "kind": dets[0].kind if dets else "",
                     "cues": dets[0].cues if dets else {}, "time": dt, "cpu": cpu})
    top1 = np.array([x["top1_iou"] for x in rows])
    top3 = np.array([x["top3_best_iou"] for x in rows])
    times = np.array([x["time"] for x in rows])
    cpus = np.array([x["cpu"] for x in rows])
    summary = {"dataset": str(dataset), "targets": len(rows), "mean_top1_iou": float(top1.mean()),
               "top1_iou_ge_0.5": float((top1 >= 0.5).mean()), "recall_top3": float((top3 >= 0.5).mean()),
               "time_mean_s": float(times.mean()), "time_median_s": float(np.median(times)),
               "cpu_mean_s": float(cpus.mean()), "cpu_median_s": float(np.median(cpus)),
               "found_share": float(np.mean([x["score"] >= det.conf["threshold"] for x in rows]))}
    print("\n| targets | mean top-1 IoU | top-1 IoU >= 0.5 | recall@3 (IoU >= 0.5) | wall s / image (mean, median) "
          "| CPU s / image (mean, median) |")
    print("|---|---|---|---|---|---|")
    print(f"| {summary['targets']} | {summary['mean_top1_iou']:.3f} | {100 * summary['top1_iou_ge_0.5']:.1f} % | "
          f"{100 * summary['recall_top3']:.1f} % | {summary['time_mean_s']:.2f}, {summary['time_median_s']:.2f} | "
          f"{summary['cpu_mean_s']:.2f}, {summary['cpu_median_s']:.2f} |")
    per_obj: dict[int, list[float]] = {}
    for x in rows:
        per_obj.setdefault(x["obj_id"], []).append(x["top1_iou"])
    print("\nper object (top-1 IoU): " + ", ".join(f"{o}: {np.mean(v):.2f}" for o, v in sorted(per_obj.items())))
    if out:
        Path(out).write_text(json.dumps({"summary": summary, "conf": det.conf, "rows": rows}, indent=1) + "\n")
        print(f"wrote {out}")
    return summary


def calibrate(n_scenes: int, conf: dict) -> float:
    from cogpose.detect import Detector
    from cogpose.detect.synthetic import table_objects_scene

    det = Detector(conf)
    present, absent = [], []
    for seed in range(n_scenes):
        sc = table_objects_scene(seed=seed, target_present=True)
        dets = det.detect(sc.scene, sc.reference, top_k=3)
        from cogpose.data.detections import mask_iou

        hit = [d.score for d in dets if mask_iou(d.mask(sc.scene.shape), sc.target_mask) >= 0.5]
        present.append(hit[0] if hit else 0.0)
        sc = table_objects_scene(seed=seed, target_present=False)
        dets = det.detect(sc.scene, sc.reference, top_k=1)
        absent.append(dets[0].score if dets else 0.0)
        print(f"scene {seed}: present {present[-1]:.3f}  absent {absent[-1]:.3f}")
    hi_absent, lo_present = float(np.percentile(absent, 95)), float(np.percentile(present, 5))
    thr = 0.5 * (hi_absent + lo_present)
    print(f"absent best score: p95 {hi_absent:.3f}; present true score: p5 {lo_present:.3f} -> threshold {thr:.3f}")
    return thr


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", default="../shared/data/ycbv_real")
    ap.add_argument("--limit", type=int, default=None, help="first N targets only")
    ap.add_argument("--no-descriptors", action="store_true", help="colour + size only (no backbone)")
    ap.add_argument("--out", default=None, help="write the per-target rows as JSON")
    ap.add_argument("--calibrate", action="store_true", help="calibrate the not-found threshold on rendered scenes")
    ap.add_argument("--scenes", type=int, default=12, help="rendered scenes for --calibrate")
    ap.add_argument("--expect", nargs="*", default=[], metavar="KEY=VALUE",
                    help="guard of a stated number, e.g. mean_top1_iou=0.781 top1_iou_ge_0.5=0.865: exit 1 when a "
                         "summary value differs by more than --tol")  # fmt: skip
    ap.add_argument("--tol", type=float, default=0.01)
    args = ap.parse_args()
    conf = {"descriptors": not args.no_descriptors}
    if args.calibrate:
        calibrate(args.scenes, conf)
    else:
        summary = bench_dataset(args.dataset, args.limit, conf, args.out)
        bad = []
        for item in args.expect:
            key, want = item.split("=", 1)
            if key not in summary:
                raise SystemExit(f"--expect {item}: no summary key {key!r} (keys: {', '.join(summary)})")
            if abs(float(summary[key]) - float(want)) > args.tol:
                bad.append(f"{key} {summary[key]:.3f} (expected {want} +- {args.tol})")
        if bad:
            raise SystemExit("drifted from the stated numbers: " + "; ".join(bad))


if __name__ == "__main__":
    main()
