"""Pose targets of pairs of a view cache that come from no pose label: :class:`PoseGraphTargets`, the container the
label-free pose graph (:mod:`cogpose.train.pose_graph`) writes and :class:`cogpose.data.view_cache.CachedPairDataset`
(``targets``) reads."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cogpose.errors import InputError
from cogpose.io import atomic_torch_save

__all__ = ["PoseGraphTargets"]


@dataclass
class PoseGraphTargets:
    """Composed targets: ``pairs [P, 2]`` view indices ``(q, r)`` of one capture and ``T [P, 4, 4]`` float64
    ``T_q_r``; ``edges`` the estimated edges with their scores and kept flags."""

    pairs: np.ndarray
    T: np.ndarray
    edges: dict[str, np.ndarray] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)
    names: list[str] = field(default_factory=list)  # the cache's view names (checked by the dataset)

    def as_dict(self) -> dict[tuple[int, int], np.ndarray]:
        """``{(q, r): T_q_r}``."""
        return {(int(q), int(r)): self.T[k] for k, (q, r) in enumerate(self.pairs)}

    def save(self, path: str | Path) -> Path:
        """Written atomically (:func:`cogpose.io.atomic_torch_save`)."""
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        return atomic_torch_save({"pairs": torch.from_numpy(self.pairs), "T": torch.from_numpy(self.T),
                                  "edges": {k: torch.from_numpy(v) for k, v in self.edges.items()},
                                  "config": self.config, "names": list(self.names), "version": 1}, path)  # fmt: skip

    @classmethod
    def load(cls, path: str | Path) -> "PoseGraphTargets":
        path = Path(path)
        if not path.is_file():
            raise InputError(f"pose graph targets: no file {path} (build it with `python -m cogpose.train.pose_graph`)")
        d = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(d, dict) or d.get("version") != 1 or "pairs" not in d:
            raise InputError(f"pose graph targets: {path} is not a pose-graph file of version 1")
        return cls(d["pairs"].numpy(), d["T"].numpy(),
                   {k: v.numpy() for k, v in d["edges"].items()}, dict(d.get("config") or {}),
                   list(d.get("names") or []))  # fmt: skip
