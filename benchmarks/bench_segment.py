"""IoU of the depth-only prompt segmenter (``cogpose segment``) on a BOP dataset.

Every annotated instance is segmented from its GT box (``bbox_visib``; ``--prompt point``: the innermost pixel
of its visible mask) and compared with its visible GT mask (``mask_visib``). Prints per-object and overall mean
IoU as markdown. Run from the repository root:

    .venv/bin/python benchmarks/bench_segment.py --dataset ../shared/data/ycbv_real [--prompt point]
"""

from __future__ import annotations

import argparse
import statistics
from collections import defaultdict

from cogpose.data.segment import bop_prompt_ious


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="../shared/data/ycbv_real", help="BOP dataset folder")
    ap.add_argument("--split", default=None, help="split folder (default: test)")
    ap.add_argument("--prompt", choices=["box", "point"], default="box",
                    help="box: the GT bbox_visib (default); point: the innermost pixel of mask_visib")
    ap.add_argument("--per-instance", action="store_true", help="also print one row per instance")
    args = ap.parse_args()
    rows = bop_prompt_ious(args.dataset, args.prompt, split=args.split)
    by_obj: dict[int, list[float]] = defaultdict(list)
    for r in rows:
        by_obj[r["obj_id"]].append(r["iou"])
    if args.per_instance:
        print("| scene | image | gt | object | prompt | IoU | mask px | GT px | error |\n|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(f"| {r['scene_id']} | {r['im_id']} | {r['gt_id']} | {r['obj_id']} | {','.join(map(str, r['prompt']))} | {r['iou']:.3f} | {r['pixels']} "
                  f"| {r['gt_pixels']} | {r.get('error', '')} |")
        print()
    print("| object | instances | mean IoU |\n|---|---|---|")
    for obj in sorted(by_obj):
        print(f"| {obj} | {len(by_obj[obj])} | {statistics.mean(by_obj[obj]):.3f} |")
    ious = [r["iou"] for r in rows]
    failed = sum(1 for r in rows if "error" in r)
    print(f"\noverall: {len(ious)} instances, mean IoU {statistics.mean(ious):.3f}, median {statistics.median(ious):.3f}, "
          f"IoU >= 0.5: {sum(i >= 0.5 for i in ious)}/{len(ious)}, errors: {failed}")


if __name__ == "__main__":
    main()
