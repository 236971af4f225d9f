"""One picture of one estimate: the pose overlay, the confidence maps and the matches, cropped to the object.

:func:`make_panel` crops the query and the reference view to one box size around their object masks (the
intrinsics are shifted with the crop, so every drawing stays exact), draws the pictures of
:func:`cogpose.vis.report.make_pictures` on the crops and stacks them with captions::

    title lines
    query: estimate (blue) / truth (white) box   |  reference view
    confidence on the query                      |  confidence on the reference   (+ colour bar 0 .. 1)
    matches query <-> reference (green: within 5 % of the object size of the truth, red: off)

Captions need Pillow (already needed to write PNGs); without it the panel has no text.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import numpy as np

from cogpose.vis.common import as_rgb

__all__ = ["crop_box", "crop_view", "make_panel"]

GAP = 8


def crop_box(masks: Sequence[np.ndarray], margin: float = 0.25, min_size: tuple[int, int] = (320, 240),
             aspect: float = 4.0 / 3.0) -> tuple[int, int]:
    """Common crop size ``(w, h)`` that holds every mask's bounding box plus ``margin`` of its size on each side.

    The size has the given ``aspect`` (w / h), is at least ``min_size`` and at most the image size.
    """
    H, W = np.asarray(masks[0]).shape[:2]
    w_need, h_need = float(min_size[0]), float(min_size[1])
    for m in masks:
        vs, us = np.nonzero(np.asarray(m))
        if len(us) == 0:
            continue
        bw, bh = us.max() - us.min() + 1, vs.max() - vs.min() + 1
        w_need = max(w_need, bw * (1 + 2 * margin))
        h_need = max(h_need, bh * (1 + 2 * margin))
    h = max(h_need, w_need / aspect)
    w = h * aspect
    if w > W or h > H:  # the whole image at most, keeping the aspect where possible
        s = min(W / w, H / h)
        w, h = w * s, h * s
    return int(round(w)), int(round(h))


def crop_view(view: Any, size: tuple[int, int]) -> Any:
    """``view`` cropped to ``size = (w, h)`` around its mask's box centre (kept inside the image), K shifted."""
    w, h = size
    H, W = view.mask.shape[:2]
    vs, us = np.nonzero(view.mask)
    cu, cv = (0.5 * (us.min() + us.max()), 0.5 * (vs.min() + vs.max())) if len(us) else (W / 2, H / 2)
    u0 = int(np.clip(round(cu - w / 2), 0, W - w))
    v0 = int(np.clip(round(cv - h / 2), 0, H - h))
    K = np.array(view.K, dtype=np.float64)
    K[0, 2] -= u0
    K[1, 2] -= v0
    sl = (slice(v0, v0 + h), slice(u0, u0 + w))
    return dataclasses.replace(view, rgb=view.rgb[sl], depth=view.depth[sl], mask=view.mask[sl], K=K,
                               sources=dict(getattr(view, "sources", {}) or {}))


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        return ImageFont.load_default()


def _text(img: np.ndarray, lines: Sequence[str], xy: tuple[int, int], size: int = 15, box: bool = True) -> np.ndarray:
    """``img`` with ``lines`` written at ``xy`` (white on a dark box); unchanged without Pillow."""
    try:
        from PIL import Image, ImageDraw
    except ImportError:  # pragma: no cover - Pillow comes with the data extra
        return img
    pil = Image.fromarray(img)
    draw = ImageDraw.Draw(pil)
    font = _font(size)
    x, y = xy
    for line in lines:
        l, t, r, b = draw.textbbox((x, y), line, font=font)
        if box:
            draw.rectangle((l - 3, t - 2, r + 3, b + 2), fill=(0, 0, 0))
        draw.text((x, y), line, fill=(255, 255, 255), font=font)
        y += (b - t) + 6
    return np.asarray(pil).copy()


def _stack(rows: list[np.ndarray], gap: int = GAP) -> np.ndarray:
    W = max(r.shape[1] for r in rows)
    out = np.zeros((sum(r.shape[0] for r in rows) + gap * (len(rows) - 1), W, 3), np.uint8)
    y = 0
    for r in rows:
        out[y : y + r.shape[0], : r.shape[1]] = r
        y += r.shape[0] + gap
    return out


def make_panel(query: Any, reference: Any, result: Any, T_gt: np.ndarray | None = None,
               title: Sequence[str] = (), crop: bool = True, n_matches: int = 40) -> np.ndarray:
    """The overlay, the confidence maps and the matches of one estimate in one ``uint8 [H, W, 3]`` picture.

    Args:
        query, reference: the :class:`~cogpose.data.views.RGBDView` pair that was estimated.
        result: its :class:`~cogpose.PoseResult`.
        T_gt: ground-truth reference -> query ``[4, 4]`` (white box, green / red match lines), optional.
        title: text lines written above the pictures.
        crop: crop both views around the object (one common size) first.
    """
    from cogpose.vis.common import side_by_side
    from cogpose.vis.report import make_pictures

    if crop:
        size = crop_box([query.mask, reference.mask])
        query, reference = crop_view(query, size), crop_view(reference, size)
    pics = make_pictures(query, reference, result, T_gt=T_gt, which=("overlay", "heatmap", "matches"),
                         n_matches=n_matches)
    w = query.rgb.shape[1]
    top = side_by_side([pics["overlay"], as_rgb(reference.rgb)], gap=GAP)
    truth = " / truth (white)" if T_gt is not None else ""
    top = _text(top, [f"query: estimate (blue){truth}"], (6, 6))
    top = _text(top, ["reference"], (w + GAP + 6, 6))
    heat = _text(pics["heatmap"], ["confidence: query"], (6, 6))
    heat = _text(heat, ["reference (bar below: 0 blue .. 1 red)"], (w + GAP + 6, 6))
    legend = "green: within 5 % of the object size of the truth, red: off" if T_gt is not None else ""
    matches = _text(pics["matches"], [f"top {n_matches} matches", legend] if legend else [f"top {n_matches} matches"],
                    (6, 6))
    rows = [top, heat, matches]
    if title:
        band = np.zeros((12 + 22 * len(title), top.shape[1], 3), np.uint8)
        rows.insert(0, _text(band, list(title), (6, 6), size=16, box=False))
    return _stack(rows)
