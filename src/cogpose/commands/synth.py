"""``cogpose synth``: render synthetic RGB-D training images on the CPU and write BOP-webdataset shards."""

from __future__ import annotations

import argparse
import json

HELP = "render synthetic RGB-D scenes (procedural objects or a mesh folder) into BOP-webdataset training shards"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--meshes", default="procedural",
                        help="folder of meshes trimesh can load (GSO, ShapeNet, YCB, BOP models; manifest.json "
                             "honoured) or 'procedural' for built-in generated objects (default)")
    parser.add_argument("--out", required=True, help="output folder (shard-XXXXXX.tar, objects.json, ...)")
    parser.add_argument("--num-images", type=int, default=200, help="number of images (default 200)")
    parser.add_argument("--views-per-object", type=int, default=4,
                        help="consecutive images that share a target object (default 4)")
    parser.add_argument("--views-per-scene", type=int, default=1,
                        help="consecutive images that show one static layout from independent cameras (must "
                             "divide --views-per-object; default 1 = every image a new layout). Views of one "
                             "layout give pairs at every relative rotation, independent layouts mostly > 90 deg")
    parser.add_argument("--camera-step", type=float, default=0.0, metavar="DEG",
                        help="> 0: the views of a layout are frames of one camera path (a hand-held capture) "
                             "whose azimuth advances DEG per frame, instead of independent cameras (needs "
                             "--views-per-scene > 1; default 0)")
    parser.add_argument("--seed", type=int, default=0, help="generation seed; images are a pure function of it")
    parser.add_argument("--images-per-shard", type=int, default=100, help="images per shard tar (default 100)")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--split", choices=["train", "val", "all"], default="train",
                        help="per-object hold-out: use only objects whose sha1(name) puts them in this split "
                             "(val = --val-percent of the names); 'all' uses every object (default train)")
    parser.add_argument("--val-percent", type=float, default=10.0, help="share of objects held out as val (%%)")
    parser.add_argument("--exclude-list", default=None,
                        help="text file of mesh names to skip (one per line, '#' comments), e.g. eval objects")
    parser.add_argument("--mesh-units", choices=["auto", "m", "cm", "mm"], default="auto",
                        help="units of the mesh files; auto guesses from the bounding-box diagonal")
    parser.add_argument("--mesh-scale", type=float, default=1.0,
                        help="extra scale applied after unit conversion (MegaPose uses 0.1 for ShapeNet)")
    parser.add_argument("--max-distractors", type=int, default=4)
    parser.add_argument("--occluder-prob", type=float, default=0.5)
    parser.add_argument("--elevation", default="10,80", metavar="LO,HI",
                        help="camera elevation range over the table in deg (default 10,80); low values, e.g. 5,20, "
                             "see objects from the side, so that views from opposite azimuths share little surface")
    parser.add_argument("--depth-noise", type=float, default=1.0, help="sensor depth noise strength (0 = exact)")
    parser.add_argument("--mask-noise", type=float, default=0.5,
                        help="probability that a written visible mask is perturbed like a segmenter's output")
    parser.add_argument("--colour-jitter", type=float, default=1.0, help="photometric jitter strength (0 = none)")
    parser.add_argument("--image-format", choices=["jpg", "png"], default="jpg")
    parser.add_argument("--workers", type=int, default=1,
                        help="processes rendering shards in parallel (output identical for any value)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def _pair(text: str, flag: str) -> tuple[float, float]:
    from cogpose.errors import InputError

    try:
        lo, hi = (float(x) for x in str(text).split(","))
    except ValueError as exc:
        raise InputError(f"{flag}: expected LO,HI (two numbers), got {text!r}") from exc
    return lo, hi


def run(args: argparse.Namespace) -> int:
    from cogpose.synth.writer import SynthConfig, generate

    conf = SynthConfig(
        out=args.out, meshes=args.meshes, num_images=args.num_images, views_per_object=args.views_per_object,
        views_per_scene=args.views_per_scene, camera_step_deg=args.camera_step,
        seed=args.seed, images_per_shard=args.images_per_shard, width=args.width, height=args.height,
        split=args.split, val_percent=args.val_percent, exclude_list=args.exclude_list,
        mesh_units=args.mesh_units, mesh_scale=args.mesh_scale, max_distractors=args.max_distractors,
        occluder_prob=args.occluder_prob, depth_noise=args.depth_noise, mask_noise=args.mask_noise,
        colour_jitter=args.colour_jitter, image_format=args.image_format,
        elevation_deg=_pair(args.elevation, "--elevation"),
    )
    report = generate(conf, progress=not args.no_progress, workers=args.workers)
    print(json.dumps({"out": args.out, **{k: (round(v, 2) if isinstance(v, float) else v) for k, v in report.items()}}))
    return 0
