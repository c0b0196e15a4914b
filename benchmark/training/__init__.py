"""Training learned methods: the :class:`Trainer` protocol, :func:`run_training`, checkpoints, scene caches.

Where things live (baselines import these; nothing in ``benchmark`` imports a baseline):

- :mod:`benchmark.training.loop`: :class:`Trainer`, :class:`TrainOptions`, :func:`run_training` (the loop
  behind ``panoscan train``), :func:`epoch_batches`.
- :mod:`benchmark.training._epochs`: the epoch machinery :func:`run_training` runs (setup, epochs,
  checkpoints, write-out; private).
- :mod:`benchmark.training.checkpoints`: :func:`save_checkpoint` / :func:`load_checkpoint` (safetensors +
  JSON sidecar, never unpickled), :func:`file_sha256`, :func:`short_sha`.
- :mod:`benchmark.training.cache`: :class:`SceneCache` (per-scene derived arrays keyed by the scene's sha256
  and the derivation's configuration).
- :mod:`benchmark.training.data`: :func:`training_data` (a dataset folder's train/val scenes and identity).

Importing this package does not import torch.
"""

from benchmark.training.cache import SceneCache, config_hash
from benchmark.training.checkpoints import (
    CheckpointError,
    file_sha256,
    load_checkpoint,
    load_sidecar,
    save_checkpoint,
    short_sha,
)
from benchmark.training.data import SceneRef, TrainingData, training_data
from benchmark.training.loop import (
    Trainer,
    TrainOptions,
    TrainResult,
    epoch_batches,
    get_trainer,
    plot_curves,
    run_training,
)

__all__ = ["Trainer", "TrainOptions", "TrainResult", "run_training", "get_trainer", "epoch_batches",
           "plot_curves", "save_checkpoint", "load_checkpoint", "load_sidecar", "file_sha256", "short_sha",
           "CheckpointError", "SceneCache", "config_hash", "SceneRef", "TrainingData", "training_data"]
