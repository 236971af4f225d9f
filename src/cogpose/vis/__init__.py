"""Pictures of a pose estimate: overlay, confidence heat maps, matches, aligned clouds.

* :func:`cogpose.vis.overlay.draw_pose_overlay` - projected 3D box of the reference cloud on the query image,
  estimate in blue, ground truth in white (``[H, W, 3]`` of the query image).
* :func:`cogpose.vis.heatmap.confidence_heatmaps` - per-pixel confidence on both views, side by side.
* :func:`cogpose.vis.matches.draw_matches` - top correspondences as lines between the two images.
* :func:`cogpose.vis.clouds.render_aligned_clouds` - the clouds before / after alignment (matplotlib Agg).
* :func:`cogpose.vis.report.make_pictures` - all of them from a :class:`~cogpose.PoseResult`.

Everything returns ``uint8 [H, W, 3]`` arrays; :func:`cogpose.vis.common.save_png` writes them atomically.
Only the cloud picture needs matplotlib (the ``vis`` extra); the rest needs numpy + torch.
"""

from __future__ import annotations

from cogpose.vis.common import save_png
from cogpose.vis.heatmap import confidence_heatmaps
from cogpose.vis.matches import draw_matches, pose_consistent_matches
from cogpose.vis.overlay import box_corners, draw_pose_overlay

__all__ = [
    "save_png",
    "draw_pose_overlay",
    "box_corners",
    "confidence_heatmaps",
    "draw_matches",
    "pose_consistent_matches",
    "render_aligned_clouds",
    "make_pictures",
    "PICTURES",
]

PICTURES = ("overlay", "heatmap", "matches", "clouds")


def __getattr__(name: str):  # lazy: matplotlib only when the cloud picture is asked for
    if name == "render_aligned_clouds":
        from cogpose.vis.clouds import render_aligned_clouds

        return render_aligned_clouds
    if name == "make_pictures":
        from cogpose.vis.report import make_pictures

        return make_pictures
    raise AttributeError(f"module 'cogpose.vis' has no attribute {name!r}")
