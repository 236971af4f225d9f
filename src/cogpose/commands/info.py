"""``cogpose info``: versions, compute device, default backbone weights, the shipped checkpoint and configs."""

from __future__ import annotations

import argparse
import importlib
import json
from pathlib import Path
from typing import Any

HELP = "print versions, device, default backbone (weights found?), the shipped checkpoint and configs"

#: distribution / module name pairs reported (module imported lazily; missing ones are reported as such)
PACKAGES = (
    ("torch", "torch"),
    ("numpy", "numpy"),
    ("open3d", "open3d"),
    ("cv2", "cv2"),
    ("transformers", "transformers"),
    ("matplotlib", "matplotlib"),
    ("pycocotools", "pycocotools"),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the information as JSON")


def _version(module: str) -> str | None:
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError:
        return None
    except (ImportError, OSError, RuntimeError, AttributeError) as exc:  # broken install, e.g. missing system library
        return f"broken ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''})"
    ver = getattr(mod, "__version__", None)
    if ver is None:
        from importlib import metadata

        try:
            ver = metadata.version(module)
        except metadata.PackageNotFoundError:
            ver = "unknown"
    return str(ver)


def device_info() -> dict[str, Any]:
    """CUDA availability, device name and the torch build."""
    import torch

    info: dict[str, Any] = {"cuda_available": bool(torch.cuda.is_available()), "torch_cuda_build": torch.version.cuda}
    if info["cuda_available"]:
        info["cuda_devices"] = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
        info["default_device"] = "cuda"
    else:
        info["cuda_devices"] = []
        info["default_device"] = "cpu"
    info["cpu_threads"] = int(torch.get_num_threads())
    return info


def backbone_info() -> dict[str, Any]:
    """Default backbone and, for every backbone, whether its pretrained weights are found (no network)."""
    from cogpose.features import DEFAULT_BACKBONE, backbone_status

    status = backbone_status()
    ok, msg = status.get(DEFAULT_BACKBONE, (False, "unknown backbone"))
    return {
        "default": DEFAULT_BACKBONE,
        "weights_found": bool(ok),
        "message": msg,
        "all": {name: {"available": bool(a), "message": m} for name, (a, m) in status.items()},
    }


def default_checkpoint_path() -> Path:
    """Where the shipped checkpoint lives: ``cogpose/assets/cog_default.pt``."""
    try:
        from cogpose.inference.checkpoint import DEFAULT_CHECKPOINT  # the estimator's own notion, when it defines one

        return Path(DEFAULT_CHECKPOINT)
    except ImportError:
        pass
    import cogpose

    return Path(cogpose.__file__).resolve().parent / "assets" / "cog_default.pt"


def _sampling_text(meta: Any) -> str | None:
    """``"1024 / 256 (trained on 512 / 128)"``: the points per view the estimator samples by default for a checkpoint
    (its ``meta["inference"]``, else its training sampling) and, when they differ, the training sampling."""
    from cogpose.estimator import checkpoint_sampling

    if not isinstance(meta, dict) or not isinstance(meta.get("n_fine"), int):
        return None
    train = (meta["n_fine"], meta.get("n_coarse"))
    sampling = checkpoint_sampling(meta)
    used = (sampling["n_fine"], sampling.get("n_coarse"))
    text = f"{used[0]} / {used[1]}"
    return text if used == train else f"{text} (trained on {train[0]} / {train[1]})"


def checkpoint_info(path: Path | None = None) -> dict[str, Any]:
    """Path, size and the version fields of a checkpoint (default: the shipped one)."""
    from cogpose.errors import CogposeError

    path = default_checkpoint_path() if path is None else Path(path)
    out: dict[str, Any] = {"path": str(path), "found": path.is_file()}
    if not path.is_file():
        return out
    out["size_bytes"] = path.stat().st_size
    try:
        from cogpose import estimator

        reader = getattr(estimator, "read_checkpoint_info", None) or getattr(estimator, "checkpoint_info", None)
    except ImportError:
        reader = None
    try:
        if reader is not None:
            meta = reader(path)
        else:
            import torch

            obj = torch.load(path, map_location="cpu", weights_only=False)
            meta = {k: obj.get(k) for k in ("format", "version", "cogpose_version", "step") if isinstance(obj, dict)}
        if isinstance(meta, dict):
            out.update({str(k): v for k, v in meta.items() if isinstance(v, (str, int, float, bool)) or v is None})
            points = _sampling_text(meta.get("meta"))
            if points:
                out["points"] = points
    except (CogposeError, OSError, RuntimeError, EOFError, ValueError) as exc:
        out["error"] = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return out


def gather() -> dict[str, Any]:
    import platform

    import cogpose

    info: dict[str, Any] = {
        "cogpose": cogpose.__version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "packages": {name: _version(mod) for name, mod in PACKAGES},
        "device": device_info(),
    }
    try:
        info["backbone"] = backbone_info()
    except ImportError as exc:
        info["backbone"] = {"error": str(exc)}
    info["checkpoint"] = checkpoint_info()
    info["configs"] = configs_info()
    return info


def configs_info() -> dict[str, Any]:
    """Folder and number of the shipped training configs (``cogpose/configs``)."""
    from cogpose.config import config_dir

    d = config_dir()
    return {"path": str(d), "count": len(list(d.rglob("*.yaml"))) if d.is_dir() else 0}


def run(args: argparse.Namespace) -> int:
    info = gather()
    if args.json:
        print(json.dumps(info, indent=1, default=str))
        return 0
    print(f"cogpose {info['cogpose']}  (python {info['python']}, {info['platform']})")
    for name, ver in info["packages"].items():
        print(f"  {name:<13} {ver if ver else 'not installed'}")
    d = info["device"]
    if d["cuda_available"]:
        print(f"device: cuda ({', '.join(d['cuda_devices'])}; torch CUDA {d['torch_cuda_build']})")
    else:
        build = "CPU-only torch build" if d["torch_cuda_build"] is None else f"torch CUDA {d['torch_cuda_build']}, no GPU visible"
        print(f"device: cpu ({d['cpu_threads']} threads; CUDA not available: {build})")
    b = info["backbone"]
    if "error" in b:
        print(f"backbone: error: {b['error']}")
    else:
        found = b.get("weights_found")
        print(f"backbone: {b['default']} (default; weights {'found' if found else 'NOT found'}: {b['message']})")
        for name, st in b["all"].items():
            if name != b["default"]:
                print(f"  {name:<12} {'available' if st['available'] else 'not available'}: {st['message']}")
    c = info["checkpoint"]
    if c["found"]:
        extra = ", ".join(f"{k} {c[k]}" for k in ("cogpose_version", "format", "version", "step", "points")
                          if c.get(k) is not None)  # fmt: skip
        print(f"checkpoint: {c['path']} ({c['size_bytes'] / 1e6:.1f} MB{', ' + extra if extra else ''})")
        if "error" in c:
            print(f"  unreadable: {c['error']}")
    else:
        print(f"checkpoint: not found at {c['path']} (pass --checkpoint PATH to demo / estimate)")
    k = info["configs"]
    print(f"configs: {k['count']} training configs in {k['path']}" if k["count"] else f"configs: none found at {k['path']}")
    return 0
