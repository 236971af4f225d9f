"""Registry of pose-estimation methods that `cogpose eval` / `cogpose bench` can run side by side.

A *method* is any object with

* ``name: str``
* ``estimate(query: RGBDView, reference: RGBDView) -> PoseResult``: the pose of the reference camera in the
  query camera, ``T_q_r`` (``x_query = R @ x_ref + t``, t in mm) and a ``score`` in [0, 1] used for BOP
  matching. See :class:`cogpose.estimator.PoseResult`.

Factories are referenced as ``"module:attribute"`` strings and imported lazily, so a method whose optional
dependency is missing (e.g. open3d) raises :class:`~cogpose.errors.DependencyError` only when it is used,
and ``cogpose bench`` can report it as skipped.
"""

from __future__ import annotations

import importlib
from typing import Any

from cogpose.errors import InputError

#: method name -> "module:factory"; factory(**options) returns a method object.
REGISTRY: dict[str, str] = {
    "cog": "cogpose.estimator:PoseEstimator.from_pretrained",
    "cog_untrained": "cogpose.estimator:PoseEstimator.untrained",
    "fpfh_ransac": "cogpose.baselines.registration:FPFHRansac",
    "fpfh_ransac_icp": "cogpose.baselines.registration:FPFHRansacICP",
    "icp": "cogpose.baselines.registration:ICP",
    "ppf": "cogpose.baselines.ppf:PPF",
    "ppf_icp": "cogpose.baselines.ppf:PPFICP",
    "feat_phs": "cogpose.baselines.feat_phs:FeatPHS",
    "feat_phs_dinov2": "cogpose.baselines.feat_phs:FeatPHSDinov2",
}


def available_methods() -> list[str]:
    return list(REGISTRY)


def get_method(name: str, **options: Any):
    """Instantiate a method by name (see :data:`REGISTRY`)."""
    if name not in REGISTRY:
        raise InputError(f"method '{name}' is unknown; choose one of {', '.join(REGISTRY)}")
    modname, _, attr = REGISTRY[name].partition(":")
    obj: Any = importlib.import_module(modname)
    for part in attr.split("."):
        obj = getattr(obj, part)
    method = obj(**options)
    if not hasattr(method, "name"):
        method.name = name
    return method
