"""``cogpose eval / bench --masks detect``: the query mask of a pair found from its reference alone."""

from __future__ import annotations

from typing import Any

__all__ = ["detect_query_view"]


def detect_query_view(ctx: Any, q: Any, reference: Any) -> tuple[Any, dict]:
    """The query view of one pair with the mask of the best detection of ``reference``'s object in its image.

    ``ctx`` is the evaluation run's context (``ctx.ds`` the BOP dataset; the :class:`~cogpose.detect.Detector`
    is built once and kept on it). The object is known to be in the image, so the best detection is used even
    under the "not found" threshold. Returns ``(view, info)`` with ``detection_score``, ``detection_time`` (s),
    ``detection_kind`` and, when the query has a GT instance, ``detection_iou`` against its visible mask.
    """
    from cogpose.data.detections import mask_iou
    from cogpose.detect.detector import Detector
    from cogpose.errors import InputError

    det = getattr(ctx, "detector", None)
    if det is None:
        det = ctx.detector = Detector()
    ds = ctx.ds
    if q.gt_id is None:
        raise InputError(f"query {q.scene_id}/{q.im_id}: --masks detect needs a GT instance for the query's view")
    scene = ds.view(q.scene_id, q.im_id, q.gt_id, mask="visib")
    dets = det.detect(scene, reference, top_k=1)
    if not dets:
        raise InputError(f"query {q.scene_id}/{q.im_id}/{q.gt_id}: the detector found no proposal in the image")
    best = dets[0]
    mask = best.mask(scene.shape)
    info = {"detection_score": best.score, "detection_time": best.time, "detection_kind": best.kind,
            "detection_iou": mask_iou(mask, scene.mask)}
    return ds.view(q.scene_id, q.im_id, q.gt_id, mask=mask), info
