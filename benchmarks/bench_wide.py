"""The wide-baseline yardstick: every method on held-out pairs binned by GT rotation over 0-180 deg.

    # once: the held-out views (11 validation meshes x 2 layouts x 12 cameras, ~6 CPU minutes)
    .venv/bin/python -m cogpose synth --meshes ../shared/meshes/train --split val --out data/wide/val \\
        --num-images 264 --views-per-object 24 --views-per-scene 12 --images-per-shard 48 --seed 11
    # the benchmark (tables, per-pair records, picture):
    .venv/bin/python benchmarks/bench_wide.py --shards data/wide/val --out out/wide \\
        --methods cog,cog_untrained,icp,fpfh_ransac_icp,fpfh_ransac,feat_phs

``scripts/make_data.sh`` renders the views. Pairs: every two target views of one validation mesh (meshes whose
name hash puts them in the 10 % hold-out, never rendered for training) are candidates; ``--per-bin`` of them
are drawn per GT-rotation bin (0-30 / 30-60 / 60-90 / 90-120 / 120-180 deg), round-robin over objects, seeded.
Views of one layout (same resting pose and table, independent cameras) give every angle; pairs across layouts
change the resting pose as a reference from another video does.

Errors: symmetry-aware rotation error of the query's object pose ``T_q_r @ T_r_model`` (deg; the symmetries are
detected from the mesh geometry, BOP-style: :func:`cogpose.eval.wide.detect_symmetries`; a ball-like object whose
rotation is undefined is left out and named), the error of the object's position in the query camera (mm) and
the time per pair. Then the cross-scene pairs of ``../shared/data/ycbv_real`` (the default single-reference
protocol's pairs whose reference is in another scene), pair by pair, with BOP's symmetries of YCB-V.

Writes ``OUT/wide.md`` (the tables), ``OUT/wide.json``, ``OUT/error_vs_rotation.png`` and per-method records
``OUT/records/<method>.jsonl``, appended pair by pair: a rerun skips the pairs already recorded (``--fresh``
starts over). A method spec may carry estimator options: ``cog:pipeline=paper``,
``cog:post.polish=false+post.verify=false`` (options joined by ``+``; :class:`cogpose.inference.post.PostConfig`),
``cog:novel.refine=true`` (the novel views with options of :class:`cogpose.features.novel_view.NovelViewSearch`),
``cog:matching.robust_iters=5`` (the model's ``matching`` conf), ``cog:backbone.finetuned=PATH`` (the backbone's
options, :func:`cogpose.features.build_backbone`) or ``cog@runs/x.pt`` (checkpoint path).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cogpose.errors import CogposeError
from cogpose.eval.wide import (
    WIDE_BINS,
    bin_label,
    bin_summary,
    cross_scene_pairs,
    paired_comparison,
    load_shard_views,
    overlap_summary,
    plot_error_vs_rotation,
    view_overlap,
    select_binned_pairs,
    symmetric_rotation_error,
    synth_symmetries,
)
from cogpose.eval.runner import read_jsonl
from cogpose.geometry.transforms import rotation_angle_deg
from cogpose.io import open_append
from cogpose.methods import get_method


def _value(text: str) -> Any:
    for cast in (int, float):
        try:
            return cast(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


# spec key prefixes -> the method's nested option they set: the estimator's post-processing switches
# (post.polish=false), the NovelViewSearch options (novel.refine=true), the model's matching conf
# (matching.robust_iters=5), the backbone's options (backbone.finetuned=PATH)
_NESTED = {"post.": "post", "novel.": "novel_views", "matching.": "matching", "backbone.": "backbone_opts"}


def build(spec: str):
    """``name[@checkpoint][:key=value+key=value...]`` -> (label, method)."""
    head, _, opts = spec.partition(":")
    name, _, ckpt = head.partition("@")
    kwargs: dict[str, Any] = {}
    for k, _, v in (o.partition("=") for o in opts.split("+") if o):
        prefix = next((p for p in _NESTED if k.startswith(p)), None)
        if prefix is None:
            kwargs[k] = _value(v)
            continue
        base = kwargs.get(_NESTED[prefix])  # novel_views=true then novel.x=...: the options turn them on too
        kwargs[_NESTED[prefix]] = {**(base if isinstance(base, dict) else {}), k[len(prefix) :]: _value(v)}
    if ckpt:
        kwargs["path"] = ckpt
    method = get_method(name, **kwargs)
    return spec, method


def run_method(method: Any, pairs: list[dict], rec_path: Path, desc: str) -> list[dict]:
    """Per-pair records, appended to ``rec_path`` as they are made; pairs already there are reused."""
    from tqdm import tqdm

    done = {r["id"]: r for r in read_jsonl(rec_path)}  # a torn last line (a kill mid-write) is re-run
    with open_append(rec_path) as fh:
        for p in tqdm(pairs, desc=desc, unit="pair", leave=False, disable=None):
            if p["id"] in done:
                continue
            q, r = p["query"], p["reference"]
            t0 = time.perf_counter()
            status, score, alts, res = "ok", None, [], None
            try:
                res = method.estimate(q, r)
                T, score = np.asarray(res.T, dtype=np.float64), float(res.score)
                alts = [np.asarray(a["T"], dtype=np.float64) for a in getattr(res, "alternatives", None) or []]
            except CogposeError as exc:
                T, status = np.full((4, 4), np.nan), f"failed: {exc}"
            dt = time.perf_counter() - t0
            if np.isfinite(T).all():
                T_obj = T @ r.pose
                rot = symmetric_rotation_error(T_obj[:3, :3], q.pose[:3, :3], p["sym_R"])
                pos = float(np.linalg.norm(T_obj[:3, 3] - q.pose[:3, 3]))
            else:
                rot, pos = 180.0, float("inf")
            rec = {"id": p["id"], "bin": p["bin"], "rotation_deg": p["rotation_deg"], "rot_err_deg": rot,
                   "pos_err_mm": pos, "time_s": dt, "status": status, "obj_id": p["obj_id"], "score": score}  # fmt: skip
            if np.isfinite(T).all():  # the relative rotation the method returned (no GT: what a flag may use)
                rec["est_rotation_deg"] = float(rotation_angle_deg(torch.from_numpy(T[:3, :3])))
            if p.get("gt_overlap") is not None:
                rec["gt_overlap"] = p["gt_overlap"]
            if hasattr(res, "ambiguous") and status == "ok":  # the flag and its evidence (cogpose.inference.ambiguity)
                rec["ambiguous"], rec["ambiguity"] = bool(res.ambiguous), res.ambiguity
            stage = res.extra.get("plan_stage") if status == "ok" and hasattr(res, "extra") else None
            if stage:  # the staged search's first stage (post.early_exit): its winner's score and error
                rec["plan_stage"] = {"score": float(stage["score"]), "exit": bool(stage["exit"]),
                                     "rot_err_deg": symmetric_rotation_error((np.asarray(stage["T"]) @ r.pose)[:3, :3],
                                                                             q.pose[:3, :3], p["sym_R"])}  # fmt: skip
            novel = res.extra.get("novel_view") if status == "ok" and hasattr(res, "extra") else None
            if novel:  # the novel views' choice: candidate, its support and the reference's own, tilt
                rec["novel_view"] = {k: (v.item() if hasattr(v, "item") else v) for k, v in novel.items()
                                     if k in ("candidate", "support", "support_own", "tilt_deg", "refined")}  # fmt: skip
            if alts:  # the rotation error of each reported alternative (the first is the returned pose)
                rec["alt_rot_err_deg"] = [symmetric_rotation_error((A @ r.pose)[:3, :3], q.pose[:3, :3], p["sym_R"])
                                          for A in alts]  # fmt: skip
            fh.write(json.dumps(rec) + "\n")
            fh.flush()
            done[p["id"]] = rec
    return [done[p["id"]] for p in pairs]


def _table(rows_by_method: dict[str, list[dict]], bins: list[str]) -> list[str]:
    lines = ["| method | " + " | ".join(f"{b} deg: med / <10 / <30" for b in bins) + " | all: med / <10 / <30 | pos. err. med (mm) | time / pair (s) |",
             "|---|" + "---|" * (len(bins) + 3)]  # fmt: skip
    best = {}
    for b in bins + ["all"]:
        vals = [next((r["under_10"] for r in rows if r["bin"] == b), -1) for rows in rows_by_method.values()]
        best[b] = max(vals) if vals else None
    for name, rows in rows_by_method.items():
        by = {r["bin"]: r for r in rows}
        cells = []
        for b in bins + ["all"]:
            r = by.get(b)
            if r is None:
                cells.append("-")
                continue
            u10 = f"{r['under_10']:.2f}"
            if best[b] is not None and r["under_10"] == best[b] and best[b] > 0:
                u10 = f"**{u10}**"
            cells.append(f"{r['median_rot_deg']:.1f} / {u10} / {r['under_30']:.2f}")
        a = by.get("all")
        tail = f" | {a['median_pos_mm']:.1f} | {a['time_s']:.3f} |" if a else " | - | - |"
        lines.append(f"| {name} | " + " | ".join(cells) + tail)
    return lines


def paired_table(first: str, first_recs: list[dict], others: dict[str, list[dict]], bins: list[str]) -> list[str]:
    """Markdown rows: each other method against ``first`` pair by pair (:func:`cogpose.eval.wide.paired_comparison`),
    per bin "pairs under 10 deg only with the first / only with the other (two-sided sign test p)"."""
    wide_bins = [b for b in WIDE_BINS if bin_label(b) in bins]
    lines = [f"| {first} vs | " + " | ".join(f"{b} deg" for b in bins) + " | all |", "|---|" + "---|" * (len(bins) + 1)]
    for name, recs in others.items():
        rows = {r["bin"]: r for r in paired_comparison(first_recs, recs, wide_bins)}
        cells = [f"{rows[b]['only_a']} / {rows[b]['only_b']} (p {rows[b]['p']:.2f})" if b in rows else "-"
                 for b in bins + ["all"]]  # fmt: skip
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return lines


def overlap_table(records_by_method: dict[str, list[dict]]) -> list[str]:
    """Markdown rows by GT shared surface (:func:`cogpose.eval.wide.overlap_summary`): per method and bin, pairs
    under 10 deg with the returned pose / with any of the top 3 alternatives, and the pairs flagged ambiguous."""
    lines = ["| method | " + " | ".join(f"shared {lab}: <10 top 1 / top 3 / flagged" for lab in
                                        ["0.0-0.1", "0.1-0.3", "0.3-0.6", "0.6-1.0"]) + " | flagged among pairs under 10 deg |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for name, recs in records_by_method.items():
        rows = {r["bin"]: r for r in overlap_summary(recs)}
        if "all" not in rows or not any(r.get("ambiguous") is not None for r in recs):
            continue
        cells = [f"{r['top1']} / {r['topk']} / {r['flagged']} of {r['pairs']}" if (r := rows.get(lab)) else "-"
                 for lab in ["0.0-0.1", "0.1-0.3", "0.3-0.6", "0.6-1.0"]]  # fmt: skip
        a = rows["all"]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {a['flagged_solved']} of {a['solved']} |")
    return lines if len(lines) > 2 else []


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shards", nargs="+", default=["data/wide/val"])
    ap.add_argument("--per-bin", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--methods", default="cog,cog_untrained,icp,fpfh_ransac_icp,fpfh_ransac,feat_phs")
    ap.add_argument("--ycbv", default="../shared/data/ycbv_real", help="BOP folder for the cross-scene pairs ('' = skip)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="out/wide")
    ap.add_argument("--bins", default="", help="only these bins, e.g. 0-30,30-60 (the same pairs as in the full run)")
    ap.add_argument("--opposite", type=int, default=0, metavar="N",
                    help="also N pairs per held-out mesh seen from opposite sides and N from 20-60 deg apart "
                         "(cogpose.eval.opposite: the pairs one reference cannot decide, for the ambiguous flag)")
    ap.add_argument("--procedural", type=int, default=0, metavar="K",
                    help="with --opposite: also K held-out procedural objects whose texture has no symmetry")
    ap.add_argument("--fresh", action="store_true", help="discard the per-pair records of an earlier run")
    ap.add_argument("--ycbv-seeds", type=int, default=1,
                    help="run the cross-scene pairs with sampling seeds 0..N-1 (method option seed=s) and report the "
                         "count over all of them too: on 8 pairs one seed's count moves by 1-2 pairs")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    (out / "records").mkdir(parents=True, exist_ok=True)

    views = load_shard_views(args.shards)
    syms, names, degenerate = synth_symmetries(args.shards)
    sel = select_binned_pairs(views, per_bin=args.per_bin, seed=args.seed, exclude_objects=degenerate)
    pairs = [{"id": f"{views[s['query']].name}|{views[s['reference']].name}", "query": views[s["query"]],
              "reference": views[s["reference"]], "rotation_deg": s["rotation_deg"], "bin": s["bin"],
              "obj_id": int(views[s["query"]].obj_id), "sym_R": syms.get(int(views[s["query"]].obj_id))}
             for s in sel]  # fmt: skip
    bins = [bin_label(b) for b in WIDE_BINS]
    if args.bins:
        wanted = [b.strip() for b in args.bins.split(",") if b.strip()]
        unknown = [b for b in wanted if b not in bins]
        if unknown:
            raise SystemExit(f"--bins: unknown bin(s) {unknown}; the bins are {bins}")
        pairs = [p for p in pairs if p["bin"] in wanted]
        bins = wanted
    from tqdm import tqdm

    for p in tqdm(pairs, desc="GT shared surface", unit="pair", leave=False, disable=None):
        p["gt_overlap"] = view_overlap(p["query"], p["reference"])
    opp: list[dict] = []
    if args.opposite:  # the pairs one reference cannot decide and their decidable twins (cogpose.eval.opposite)
        from cogpose.eval.opposite import opposite_view_pairs

        opp = opposite_view_pairs(args.shards[0], per_object=args.opposite, seed=args.seed)
        if args.procedural:  # objects whose texture has no symmetry (cogpose.eval.opposite.procedural_objects)
            from cogpose.eval.opposite import procedural_objects

            opp += opposite_view_pairs(objects=procedural_objects(args.procedural), per_object=args.opposite,
                                       seed=args.seed + 1)  # fmt: skip
        for p in tqdm(opp, desc="GT shared surface (opposite views)", unit="pair", leave=False, disable=None):
            p["gt_overlap"] = view_overlap(p["query"], p["reference"])
        print(f"{len(opp)} opposite / near view pairs ({args.opposite} per mesh)", flush=True)
    counts = {b: sum(1 for p in pairs if p["bin"] == b) for b in bins}
    sym_objs = [names[o] for o, R in syms.items() if len(R) > 1 and o not in degenerate]
    head = (f"{len(pairs)} held-out synthetic pairs of {len({p['obj_id'] for p in pairs})} unseen meshes "
            f"({', '.join(f'{b}: {n}' for b, n in counts.items())}); symmetric (symmetry-aware error): "
            f"{', '.join(sym_objs) or 'none'}; left out (rotation undefined): "
            f"{', '.join(names[o] for o in degenerate) or 'none'}")  # fmt: skip
    print(head, flush=True)
    cross = []
    if args.ycbv and Path(args.ycbv).is_dir():
        cross = cross_scene_pairs(args.ycbv)
        for p in cross:
            p["id"] = "ycbv:" + p["label"]
            p["gt_overlap"] = view_overlap(p["query"], p["reference"])
        print(f"{len(cross)} cross-scene pairs of {args.ycbv}", flush=True)

    results: dict[str, dict] = {}
    for spec in args.methods.split(","):
        spec = spec.strip()
        try:
            label, method = build(spec)
        except CogposeError as exc:
            print(f"{spec}: skipped ({exc})", flush=True)
            continue
        rec_file = out / "records" / (spec.replace("/", "_").replace(":", "_").replace("@", "_") + ".jsonl")
        if args.fresh and rec_file.exists():
            rec_file.unlink()
        recs = run_method(method, pairs, rec_file, f"{label} synthetic")
        ro = run_method(method, opp, rec_file, f"{label} opposite views") if opp else []
        rc = run_method(method, cross, rec_file, f"{label} ycbv") if cross else []
        rc_seeds = list(rc)
        for seed in range(1, max(int(args.ycbv_seeds), 1)) if cross else []:
            _, m_s = build(spec + ("+" if ":" in spec else ":") + f"seed={seed}")
            tagged = [{**p, "id": f"{p['id']}#seed{seed}"} for p in cross]
            rc_seeds += run_method(m_s, tagged, rec_file, f"{label} ycbv seed {seed}")
        rows = bin_summary(recs)
        results[label] = {"rows": rows, "records": recs, "ycbv_cross": rc, "ycbv_seeds": rc_seeds, "opposite": ro}
        if recs:  # (--per-bin 0: only the cross-scene pairs)
            a = rows[-1]
            print(f"  {label}: all bins median {a['median_rot_deg']:.1f} deg, <10 deg {a['under_10']:.2f}, "
                  + ", ".join(f"{r['bin']} {r['under_10']:.2f}" for r in rows[:-1]), flush=True)  # fmt: skip
            with_alts = [r for r in recs if r.get("alt_rot_err_deg")]
            if with_alts:  # the reported alternatives: is the right pose among the top 3?
                top3 = sum(min(r["alt_rot_err_deg"][:3]) < 10 for r in with_alts)
                top1 = sum(r["rot_err_deg"] < 10 for r in with_alts)
                print(f"  {label}: under 10 deg, top 1 {top1} / any of the top 3 alternatives {top3} of {len(with_alts)} "
                      "pairs; " + ", ".join(f"{b} {sum(r['rot_err_deg'] < 10 for r in with_alts if r['bin'] == b)} / "
                                            f"{sum(min(r['alt_rot_err_deg'][:3]) < 10 for r in with_alts if r['bin'] == b)}"
                                            for b in dict.fromkeys(r["bin"] for r in with_alts)), flush=True)  # fmt: skip
        if rc:
            print(f"  {label}: ycbv cross-scene pairs under 15 deg: {sum(r['rot_err_deg'] < 15 for r in rc)} of "
                  f"{len(rc)}" + (f"; over {args.ycbv_seeds} sampling seeds {sum(r['rot_err_deg'] < 15 for r in rc_seeds)} "
                                  f"of {len(rc_seeds)}" if len(rc_seeds) > len(rc) else ""), flush=True)  # fmt: skip

    cmd = "benchmarks/bench_wide.py " + " ".join(f"--{k.replace('_', '-')} {v if not isinstance(v, list) else ' '.join(v)}"
                                                 for k, v in vars(args).items() if k not in ("fresh",))  # fmt: skip
    lines = [f"# Wide-baseline yardstick", "", head + ".", "",
             "Per GT-rotation bin: median symmetry-aware rotation error (deg) / share of pairs under 10 deg / under 30 deg "
             "(best share under 10 deg in bold).", ""]  # fmt: skip
    lines += _table({k: v["rows"] for k, v in results.items()}, bins)
    if len(results) > 1 and next(iter(results.values()))["records"]:
        first = next(iter(results))
        lines += ["", f"Pair by pair against {first}: pairs under 10 deg only with {first} / only with the other "
                  "method, and the two-sided sign test's p on them (small: more than the luck of the draw; "
                  "`benchmarks/compare_wide.py` pools several draws).", ""]  # fmt: skip
        lines += paired_table(first, results[first]["records"],
                              {k: v["records"] for k, v in results.items() if k != first}, bins)  # fmt: skip
    amb = overlap_table({k: v["records"] for k, v in results.items()})
    if opp:
        extra = overlap_table({f"{k}, opposite / near views": v["opposite"] for k, v in results.items()})
        amb = amb + extra[2:] if amb else extra
    if amb:
        lines += ["", "By GT shared surface (the mean share of each view's points the other view has within 5 % of the "
                  "extent under the GT pose, no symmetries: the same surface points; `cogpose.eval.wide.view_overlap`): "
                  "pairs under 10 deg (symmetry-aware) with the returned pose / with any of the top 3 alternatives / "
                  "flagged ambiguous (`cogpose.inference.ambiguity`), of the bin's pairs"
                  + ("; with --opposite also the pairs of `cogpose.eval.opposite`" if opp else "") + ".", ""] + amb
        print("\n".join(amb), flush=True)
    if cross:
        lines += ["", f"Cross-scene pairs of `{args.ycbv}` (rotation error in deg, symmetry-aware; BOP symmetries; "
                  "\"amb\": flagged ambiguous; overlap: the query's share, shared: `view_overlap`):", ""]
        lines += ["| pair (scene/image/gt query <- reference) | object | GT rotation | overlap | shared | "
                  + " | ".join(results) + " |", "|---|---|---|---|---|" + "---|" * len(results)]  # fmt: skip
        for i, p in enumerate(cross):
            recs_i = [results[m]["ycbv_cross"][i] for m in results]
            cells = [f"{r['rot_err_deg']:.1f}" + (" amb" if r.get("ambiguous") else "") for r in recs_i]
            ov = "-" if p["overlap"] is None else f"{p['overlap']:.2f}"
            lines.append(f"| {p['label']} | {p['obj_id']} | {p['rotation_deg']:.1f} | {ov} | {p['gt_overlap']:.2f} | "
                         + " | ".join(cells) + " |")  # fmt: skip
        lines.append("| **pairs under 15 deg** | | | | | " + " | ".join(
            str(sum(r["rot_err_deg"] < 15 for r in results[m]["ycbv_cross"])) for m in results) + " |")
        if int(args.ycbv_seeds) > 1:
            lines.append(f"| **over sampling seeds 0-{int(args.ycbv_seeds) - 1}** | | | | | " + " | ".join(
                f"{sum(r['rot_err_deg'] < 15 for r in results[m]['ycbv_seeds'])} of {len(results[m]['ycbv_seeds'])}"
                for m in results) + " |")  # fmt: skip
    lines += ["", f"Command: `{cmd}`", ""]
    (out / "wide.md").write_text("\n".join(lines))
    (out / "wide.json").write_text(json.dumps({"header": head, "methods": {k: {"rows": v["rows"], "ycbv_cross": v["ycbv_cross"],
                                                                             "ycbv_seeds": v["ycbv_seeds"]}
                                                                         for k, v in results.items()}}, indent=1))  # fmt: skip
    if results:
        plot_error_vs_rotation({k: v["records"] for k, v in results.items()}, out / "error_vs_rotation.png")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
