"""``cogpose detect``: find the object of a reference view in a scene, from the reference alone.

``cogpose detect --scene DIR --reference DIR --out det.json [--top K] [--vis out.png]``: the scene folder needs
``rgb.png``, ``depth.png`` and a camera file (no mask); the reference folder is a view folder with its object
mask (or ``--reference-box`` / ``--reference-point`` / ``--reference-mask``, as for ``cogpose estimate``). The
``K`` best proposals (:class:`cogpose.detect.Detector`) are written as a BOP detection JSON (COCO RLE masks, the
format :mod:`cogpose.data.detections` reads, and ``cogpose estimate --mask det.json`` when it holds one entry).
When the best score is under the detector's threshold the output says "not found", the file still holds the
ranked candidates, and the exit code is 1.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HELP = "find the reference's object in a scene RGB-D folder (no mask needed) -> BOP detection JSON"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", required=True, metavar="DIR", help="scene folder: rgb.png, depth.png, camera file")
    parser.add_argument("--reference", required=True, metavar="DIR", help="reference view folder (with mask.png)")
    parser.add_argument("--out", required=True, metavar="JSON", help="write the detections here (BOP / COCO RLE)")
    parser.add_argument("--top", type=int, default=3, metavar="K", help="detections written (default 3)")
    parser.add_argument("--vis", metavar="PNG", default=None, help="write the picture of the detections here")
    parser.add_argument("--scene-camera", metavar="FILE", default=None, help="scene intrinsics file")
    parser.add_argument("--reference-camera", metavar="FILE", default=None, help="reference intrinsics file")
    parser.add_argument("--reference-mask", metavar="FILE", default=None,
                        help="reference mask instead of REFERENCE/mask.png: an image or a COCO-RLE JSON")
    parser.add_argument("--reference-box", metavar="X0,Y0,X1,Y1", default=None,
                        help="segment the reference object from depth inside this box (cogpose segment)")
    parser.add_argument("--reference-point", metavar="U,V", default=None,
                        help="segment the reference object under this pixel from depth (cogpose segment)")
    parser.add_argument("--threshold", type=float, default=None,
                        help="score under which the object counts as not found (default: the detector's calibrated one)")
    parser.add_argument("--no-descriptors", action="store_true",
                        help="colour and size cues only (no image backbone; faster, less discriminative; the "
                             "default threshold was calibrated with the backbone, so scores run higher without it)")


def run(args: argparse.Namespace) -> int:
    from cogpose.commands.estimate import load_view
    from cogpose.data.detections import save_detections
    from cogpose.detect import Detector
    from cogpose.detect.io import detections_picture, load_scene
    from cogpose.errors import InputError

    if args.top < 1:
        raise InputError(f"--top {args.top}: must be >= 1")
    for opt, val in (("--out", args.out), ("--vis", args.vis)):
        if val and Path(val).is_dir():
            raise InputError(f"{opt} {val}: is a folder; give a file name")
    scene = load_scene(args.scene, args.scene_camera)
    reference = load_view(args.reference, args.reference_mask, "reference", args.reference_camera,
                          args.reference_box, args.reference_point)
    conf: dict = {"descriptors": not args.no_descriptors}
    if args.threshold is not None:
        conf["threshold"] = float(args.threshold)
    det = Detector(conf)
    dets = det.detect(scene, reference, top_k=args.top)
    found = det.found(dets)
    save_detections(args.out, dets)
    for rank, d in enumerate(dets):
        x, y, w, h = (int(v) for v in d.bbox)
        cues = ", ".join(f"{k} {v:.2f}" for k, v in d.cues.items())
        print(f"#{rank + 1} score {d.score:.3f}  box [{x}, {y}, {w}, {h}]  {int(d.mask(scene.shape).sum())} px  "
              f"({d.kind}; {cues})")
    if dets:
        print(f"time {dets[0].time:.2f} s")
    written = [str(args.out)]
    if args.vis:
        from cogpose.io import atomic_write_bytes
        from cogpose.vis.common import encode_png

        atomic_write_bytes(encode_png(detections_picture(scene, reference, dets, found, det.conf["threshold"])),
                           Path(args.vis))
        written.append(str(args.vis))
    print("wrote " + ", ".join(written))
    if not found:
        best = f"{dets[0].score:.3f}" if dets else "none (no proposal above the supporting plane)"
        print(f"cogpose detect: not found: the object of {args.reference} is not in {args.scene} "
              f"(best score {best} < threshold {det.conf['threshold']:.3f})", file=sys.stderr)
        return 1
    print(f"found: best score {dets[0].score:.3f} >= threshold {det.conf['threshold']:.3f}")
    return 0
