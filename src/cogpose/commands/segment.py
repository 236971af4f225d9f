"""``cogpose segment``: an object mask from a box or a point prompt, computed from depth alone.

For users without an image segmenter: ``cogpose segment VIEW --box x0,y0,x1,y1 --out mask.png`` (or ``--point u,v``)
writes the mask of the object under the prompt (:mod:`cogpose.data.segment`: supporting plane removed by RANSAC,
the 3D-connected cluster under the prompt kept, small depth holes closed). ``VIEW`` is a view folder with
``depth.png`` and a camera file (``camera.json``, ``camera_info.yaml``, ``calibration.yaml``, ...); ``mask.png`` is
not needed. ``cogpose estimate --query-box / --query-point / --reference-box / --reference-point`` run the same
segmenter instead of reading a mask.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

HELP = "object mask of a view folder from a box (--box x0,y0,x1,y1) or a point (--point u,v), from depth alone"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("view", metavar="VIEW", help="view folder (depth.png + camera.json / camera_info.yaml / ...)")
    prompt = parser.add_mutually_exclusive_group(required=True)
    prompt.add_argument("--box", metavar="X0,Y0,X1,Y1",
                        help="box around the object, pixels, corners inclusive (BOP [x, y, w, h] = x,y,x+w,y+h)")
    prompt.add_argument("--point", metavar="U,V", help="a pixel on the object (column, row)")
    parser.add_argument("--out", required=True, metavar="PNG", help="write the mask here (8-bit, 0/255)")
    parser.add_argument("--camera", metavar="FILE", default=None,
                        help="intrinsics file instead of the folder's (camera.json, ROS CameraInfo / OpenCV YAML or JSON)")
    parser.add_argument("--vis", metavar="PNG", default=None,
                        help="also write the colour image with the mask tinted (needs VIEW/rgb.png)")


def mask_png(mask: np.ndarray) -> bytes:
    """PNG bytes of a ``bool [H, W]`` mask as an 8-bit single-channel 0/255 image."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(mask.astype(np.uint8) * 255, mode="L").save(buf, format="PNG")
    return buf.getvalue()


def run(args: argparse.Namespace) -> int:
    from cogpose.data.segment import segment_folder
    from cogpose.errors import InputError
    from cogpose.io import atomic_write_bytes
    from cogpose.vis.common import encode_png

    for opt, val in (("--out", args.out), ("--vis", args.vis)):
        if val and Path(val).is_dir():
            raise InputError(f"{opt} {val}: is a folder; give a file name")
    seg = segment_folder(args.view, box=args.box, point=args.point, camera=args.camera, box_name="--box",
                         point_name="--point")
    files = {Path(args.out): mask_png(seg.mask)}
    if args.vis:
        from cogpose.data.views import read_rgb

        rgb = read_rgb(Path(args.view) / "rgb.png").astype(np.float32)
        if rgb.shape[:2] != seg.mask.shape:
            raise InputError(f"{Path(args.view) / 'rgb.png'}: size differs from depth.png")
        rgb[seg.mask] = 0.5 * rgb[seg.mask] + 0.5 * np.array([0.0, 255.0, 0.0])
        files[Path(args.vis)] = encode_png(rgb.astype(np.uint8))
    for path, data in files.items():
        atomic_write_bytes(data, path)
    kind, where = seg.prompt
    plane = (f"plane removed ({seg.info['plane_removed']} px, {100 * seg.plane.inlier_fraction:.0f}% of the "
             "surroundings)" if seg.plane is not None else "no supporting plane found")
    print(f"{kind} {','.join(map(str, where))}: mask {seg.info['pixels']} px ({seg.info['depth_pixels']} with depth, "
          f"{seg.info['holes_closed']} holes closed), {plane}, {seg.info['clusters']} clusters")
    print("wrote " + ", ".join(str(p) for p in files))
    return 0
