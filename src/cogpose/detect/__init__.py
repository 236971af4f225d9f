"""Find the object of a reference view in a query RGB-D scene (no mask, no prompt): :class:`Detector`.

* :mod:`cogpose.detect.proposals` - class-agnostic proposals from depth and colour;
* :mod:`cogpose.detect.scoring` - colour, metric size and descriptor cues against the reference;
* :mod:`cogpose.detect.detector` - :class:`Detector` (``default_conf``, ``detect``) and BOP detection output;
* :func:`mask_query` - the hook of :meth:`cogpose.estimator.PoseEstimator.estimate` for a query without mask.
"""

from __future__ import annotations

from typing import Any

from cogpose.detect.detector import Detector, ObjectNotFound, ScoredDetection, default_conf

__all__ = ["Detector", "ObjectNotFound", "ScoredDetection", "default_conf", "mask_query", "needs_mask"]


def needs_mask(view: Any) -> bool:
    """True when ``view`` has no usable object mask (``None`` or empty): the query must be detected first."""
    import numpy as np

    if not all(hasattr(view, a) for a in ("rgb", "depth", "K")):
        return False  # not a view: the estimator's own checks say so
    m = getattr(view, "mask", None)
    return m is None or not np.asarray(m).any()


def mask_query(estimator: Any, query: Any, reference: Any, detector: Detector | None = None) -> Any:
    """``query`` itself when it has a mask, else ``query`` with the mask of the best detection of
    ``reference``'s object in it.

    The detected view's ``sources["mask"]`` says it was detected (with the score) and its ``detection`` holds
    the :class:`ScoredDetection`. ``estimator`` (a :class:`~cogpose.estimator.PoseEstimator` or ``None``): its
    feature backbone is reused when it is the detector's (no second copy of the weights).

    Raises:
        ObjectNotFound: the best score is under the detector's threshold.
        InputError: a query without depth or a reference without a mask.
    """
    if not needs_mask(query):
        return query
    if detector is None:
        backbone = None
        if estimator is not None and getattr(estimator, "backbone_name", None) == default_conf["backbone"]:
            # the image backbone itself (a point-described backbone's base: the detector has no points)
            backbone = getattr(estimator.backbone, "base", estimator.backbone)
        detector = Detector(backbone=backbone)
    name = f"{getattr(query, 'name', '') or 'query'} (no object mask given)"
    mask, best = detector.best_mask(query, reference, name=name)
    view = query.with_mask(mask)
    view.sources["mask"] = f"detected from the reference (score {best.score:.3f}, {best.kind} proposal)"
    view.detection = best
    return view
