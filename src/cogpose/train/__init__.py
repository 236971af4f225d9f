"""Training COG: the loop (one process or DDP), its data streams, checkpoints, logs, validation and plots.

* :mod:`cogpose.train.trainer` - the training loop (:class:`~cogpose.train.trainer.Trainer`, :func:`train`),
  single process or PyTorch DDP under ``torchrun``;
* :mod:`cogpose.train.data` - deterministic, resumable per-rank pair streams over BOP-webdataset shard folders;
* :mod:`cogpose.train.distributed` - process-group setup (env://, nccl / gloo) and collectives;
* :mod:`cogpose.train.checkpoint` - atomic, complete training checkpoints; export to the estimator format;
* :mod:`cogpose.train.logging` - resumable CSV + TensorBoard logs;
* :mod:`cogpose.train.validate` - pose errors on held-out pairs (median rotation / translation error, accuracy
  under 5/10/15 degrees) for models, checkpoints and baselines;
* :mod:`cogpose.train.plots` - training curves PNG.

Submodules are imported on demand (they need torch only; tensorboard / matplotlib / webdataset when used).
"""

from __future__ import annotations

__all__ = ["train", "Trainer", "default_config"]


def __getattr__(name: str):
    if name in __all__:
        from cogpose.train import trainer

        return getattr(trainer, name)
    raise AttributeError(f"module 'cogpose.train' has no attribute {name!r}")
