"""The one device resolver of the package: a device name (or ``None`` / ``"auto"``) -> :class:`torch.device`."""

from __future__ import annotations

from typing import Any

import torch

from cogpose.errors import DeviceError

__all__ = ["resolve_device"]


def resolve_device(device: Any = None, *, local_rank: int | None = None, name: str = "device") -> torch.device:
    """``"cpu"``, ``"cuda"``, ``"cuda:N"``, a :class:`torch.device` or ``None`` / ``"auto"`` (CUDA when available).

    Args:
        device: the requested device.
        local_rank: with ``"cuda"`` / ``"auto"``, pick GPU ``local_rank`` (modulo the GPU count; distributed
            training) instead of the current one.
        name: the parameter named in error messages (e.g. ``"train.device"``; the CLI passes its flag).

    Raises:
        DeviceError: CUDA asked for but absent, a CUDA index that does not exist, or another device type.
    """
    if isinstance(device, torch.device):
        text = str(device)
    else:
        text = "auto" if device is None else str(device).strip().lower()
    if text in ("", "auto"):
        text = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(text)
    except RuntimeError as exc:
        raise DeviceError(f"{name} {device}: unknown device (use cpu, cuda or cuda:N)") from exc
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            build = "is a CPU-only build" if torch.version.cuda is None else "sees no GPU"
            raise DeviceError(
                f"{name} {device}: CUDA is not available (torch {torch.__version__} {build}); use {name} cpu or "
                "install a CUDA build of torch (docs/USAGE.md)"
            )
        count = torch.cuda.device_count()
        if dev.index is None and local_rank is not None:
            dev = torch.device("cuda", int(local_rank) % max(count, 1))
        elif dev.index is not None and dev.index >= count:
            raise DeviceError(f"{name} {device}: only {count} CUDA device(s) present")
    elif dev.type != "cpu":
        raise DeviceError(f"{name} {device}: unsupported device type {dev.type!r} (use cpu or cuda)")
    return dev
