"""Synthetic RGB-D training data on the CPU: procedural or loaded objects in random scenes, written as shards.

* :mod:`cogpose.synth.objects` - :class:`SynthObject` (triangle mesh in mm + surface colour model) and the
  mesh-folder loader (anything trimesh reads: GSO, ShapeNet, YCB, BOP models; metres/cm/mm).
* :mod:`cogpose.synth.procedural` - procedural objects (varied shapes with coloured / textured surfaces made by
  code), so generation works with nothing downloaded.
* :mod:`cogpose.synth.renderer` - Open3D ``RaycastingScene`` renderer (depth, instance ids, shaded colour).
* :mod:`cogpose.synth.scene` - random scenes (supporting plane, distractors, occluders, cameras) and the sensor
  models (depth noise / missing pixels, mask noise, colour jitter).
* :mod:`cogpose.synth.writer` - BOP-webdataset shard writer and the resumable, deterministic generator behind
  ``cogpose synth``.

Heavy dependencies (open3d, trimesh, cv2, pycocotools) are imported inside functions.
"""

from __future__ import annotations

__all__ = ["SynthConfig", "generate"]


def __getattr__(name: str):  # lazy
    if name in ("SynthConfig", "generate"):
        from cogpose.synth import writer

        return getattr(writer, name)
    raise AttributeError(f"module 'cogpose.synth' has no attribute {name!r}")
