"""Inference: the result type, the checkpoint format and the post-processing after the network pass.

:class:`cogpose.estimator.PoseEstimator` composes them with the model and the backbone.
"""

from cogpose.inference.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_FORMAT_VERSION,
    DEFAULT_CHECKPOINT,
    SAMPLING_KEYS,
    checkpoint_sampling,
    load_checkpoint,
    read_checkpoint_info,
    resolve_checkpoint,
    save_checkpoint,
    shipped_checkpoints,
)
from cogpose.inference.post import PairCache, PostConfig, PostOutput, PostProcessor, appearance_columns
from cogpose.inference.result import PoseResult

__all__ = [
    "PoseResult",
    "PostConfig",
    "PostProcessor",
    "PostOutput",
    "PairCache",
    "appearance_columns",
    "save_checkpoint",
    "load_checkpoint",
    "read_checkpoint_info",
    "resolve_checkpoint",
    "shipped_checkpoints",
    "checkpoint_sampling",
    "DEFAULT_CHECKPOINT",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_FORMAT_VERSION",
    "SAMPLING_KEYS",
]
