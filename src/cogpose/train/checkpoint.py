"""Training checkpoints that survive a crash at any moment.

A checkpoint is one ``torch.save`` file holding everything needed to continue a run bit-for-bit:

* ``model`` (the unwrapped module's state dict), ``optimizer``, ``scheduler``, ``scaler`` (fp16 GradScaler),
* ``step`` (optimiser steps done), ``data`` (one entry per rank: ``{"epoch", "batches"}`` = batches of that epoch
  already consumed, the stream being seeded per epoch so the rest can be replayed deterministically),
* ``rng`` (one entry per rank: python ``random``, numpy and torch CPU/CUDA generator states),
* ``config`` (the merged run config), ``format``/``cogpose_version``, ``time``.

Files are written atomically: serialise into a temporary file in the same folder, ``fsync`` it, then
``os.replace`` it over the target (atomic on POSIX) and ``fsync`` the folder, so a SIGKILL leaves either the old or
the new checkpoint, never a truncated one.
"""

from __future__ import annotations

import io
import pickle
import random
import re
import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from cogpose import __version__
from cogpose.errors import CheckpointError, InputError
from cogpose.io import atomic_torch_save, atomic_write_bytes

FORMAT = "cogpose-train-ckpt-v1"
LAST = "last.pt"
_STEP_RE = re.compile(r"^step_(\d+)\.pt$")


def capture_rng_state() -> dict[str, Any]:
    """States of python ``random``, numpy's global generator and torch (CPU and every CUDA device)."""
    state: dict[str, Any] = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state`."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(torch.as_tensor(state["torch"], dtype=torch.uint8).cpu())
    if "cuda" in state and torch.cuda.is_available():
        cuda_states = state["cuda"]
        if len(cuda_states) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all([torch.as_tensor(s, dtype=torch.uint8).cpu() for s in cuda_states])


def step_path(ckpt_dir: str | Path, step: int) -> Path:
    return Path(ckpt_dir) / f"step_{step:08d}.pt"


def list_step_checkpoints(ckpt_dir: str | Path) -> list[tuple[int, Path]]:
    """``[(step, path), ...]`` of the ``step_XXXXXXXX.pt`` files, sorted by step."""
    ckpt_dir = Path(ckpt_dir)
    if not ckpt_dir.is_dir():
        return []
    out = []
    for p in ckpt_dir.iterdir():
        m = _STEP_RE.match(p.name)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out)


def save_training_checkpoint(
    ckpt_dir: str | Path,
    state: dict[str, Any],
    keep_last: int = 3,
    keep_every: int = 0,
) -> Path:
    """Write ``last.pt`` and ``step_<step>.pt`` atomically; prune older step files.

    ``keep_last`` step files are kept (0 keeps none but ``last.pt``), plus every multiple of ``keep_every``
    steps when it is > 0. Returns the path of ``last.pt``.
    """
    ckpt_dir = Path(ckpt_dir)
    state = dict(state)
    state.setdefault("format", FORMAT)
    state.setdefault("cogpose_version", __version__)
    state.setdefault("time", time.time())
    step = int(state["step"])
    buf = io.BytesIO()
    torch.save(state, buf)
    payload = buf.getvalue()
    last = ckpt_dir / LAST
    if keep_last > 0 or (keep_every > 0 and step % keep_every == 0):
        atomic_write_bytes(payload, step_path(ckpt_dir, step))
    atomic_write_bytes(payload, last)
    if keep_last >= 0:
        steps = list_step_checkpoints(ckpt_dir)
        old = steps[: max(len(steps) - keep_last, 0)]
        for s, p in old:
            if keep_every > 0 and s % keep_every == 0:
                continue
            try:
                p.unlink()
            except FileNotFoundError:  # pragma: no cover - another process pruned it
                pass
    return last


def load_training_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a training checkpoint written by :func:`save_training_checkpoint` (checks its format)."""
    path = Path(path)
    if path.is_dir():
        path = path / LAST
    if not path.is_file():
        raise CheckpointError(f"checkpoint '{path}': file does not exist")
    try:
        state = torch.load(path, map_location=map_location, weights_only=False)
    except (RuntimeError, EOFError, OSError, ValueError, pickle.UnpicklingError) as exc:
        raise CheckpointError(f"checkpoint '{path}': cannot be read ({exc})") from exc
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(
            f"checkpoint '{path}': not a cogpose training checkpoint (format {state.get('format') if isinstance(state, dict) else type(state).__name__!r}, expected {FORMAT})"
        )
    for key in ("model", "optimizer", "step"):
        if key not in state:
            raise CheckpointError(f"checkpoint '{path}': missing entry '{key}'")
    return state


def find_resume_checkpoint(ckpt_dir: str | Path) -> Path | None:
    """The checkpoint to resume from: ``last.pt`` if readable, else the newest readable ``step_*.pt``."""
    ckpt_dir = Path(ckpt_dir)
    candidates = [ckpt_dir / LAST] + [p for _, p in reversed(list_step_checkpoints(ckpt_dir))]
    for p in candidates:
        if not p.is_file():
            continue
        try:
            load_training_checkpoint(p)
        except CheckpointError:
            continue
        return p
    return None


def check_inference(inference: Mapping[str, Any] | None) -> dict[str, Any]:
    """``{n_fine, n_coarse, image_size, inplane}`` (any subset) as positive ints and ``novel_views`` as one of
    its values (true, false, "refine"); InputError naming a bad entry."""
    from cogpose.inference.checkpoint import CHOICE_KEYS, SAMPLING_KEYS, is_choice

    out: dict[str, Any] = {}
    for k, v in dict(inference or {}).items():
        if k not in SAMPLING_KEYS:
            raise InputError(f"export.inference: unknown key '{k}' (known: {', '.join(SAMPLING_KEYS)})")
        if k in CHOICE_KEYS:
            if not is_choice(k, v):
                raise InputError(f"export.inference.{k}: expected one of {list(CHOICE_KEYS[k])}, got {v!r}")
            out[k] = v
            continue
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise InputError(f"export.inference.{k}: expected a positive integer, got {v!r}")
        out[k] = int(v)
    if out.get("n_coarse", 0) > out.get("n_fine", 1 << 30):
        raise InputError(f"export.inference: n_coarse {out['n_coarse']} exceeds n_fine {out['n_fine']}")
    return out


def export_for_inference(
    train_ckpt: str | Path, out_path: str | Path, inference: Mapping[str, Any] | None = None
) -> Path:
    """Turn a training checkpoint (or a run folder) into the estimator's checkpoint file.

    Uses :func:`cogpose.inference.checkpoint.save_checkpoint` (model weights + the model and backbone configuration only;
    no optimiser state), so :meth:`cogpose.estimator.PoseEstimator.from_pretrained` can load it. ``inference``
    (``{n_fine, n_coarse, image_size}``, config ``export.inference``) is stored as ``meta["inference"]``: the
    sampling the estimator then uses by default instead of the training sampling (``meta["n_fine"]`` ...).
    """
    inference = check_inference(inference)
    from cogpose.inference.checkpoint import save_checkpoint
    from cogpose.model import COG

    train_ckpt = Path(train_ckpt)
    if train_ckpt.is_dir():
        ckpt_dir = train_ckpt / "checkpoints" if (train_ckpt / "checkpoints").is_dir() else train_ckpt
        found = find_resume_checkpoint(ckpt_dir)
        if found is None:
            raise CheckpointError(f"run '{train_ckpt}': no readable training checkpoint found")
        train_ckpt = found
    state = load_training_checkpoint(train_ckpt)
    cfg = state.get("config", {})
    model = COG(cfg.get("model"))
    model.load_state_dict(state["model"])
    model.eval()
    reader = dict((cfg.get("data") or {}).get("reader") or {})
    meta = {
        "train_step": int(state["step"]),
        "train_max_steps": int(state.get("max_steps", 0) or 0),
        "source": str(train_ckpt),
        # the sampling the model was trained with (the estimator defaults are the paper's 1024 / 256 / 224)
        "n_fine": int(reader.get("n_fine", 1024)),
        "n_coarse": int(reader.get("n_coarse", 256)),
        "image_size": int(reader.get("image_size", 224)),
        "loss": cfg.get("loss"),
        "train": cfg.get("train"),
        "data": {k: v for k, v in (cfg.get("data") or {}).items() if k in ("train", "val", "fraction", "cache")},
    }
    if inference:
        meta["inference"] = inference
    backbone = cfg.get("backbone")
    opts = dict(backbone) if isinstance(backbone, Mapping) else {"name": backbone}
    name = opts.pop("name", None)
    if state.get("descriptor") is not None:  # a descriptor trained with the network: its weights, not the file's
        opts["point_descriptor"] = state["descriptor"]
        meta["descriptor_tuned"] = True
    return save_checkpoint(Path(out_path), model, backbone=name, backbone_opts=opts, meta=meta)
