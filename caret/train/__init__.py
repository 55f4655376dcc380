"""Training CaRET (thesis section 4.3): the full objective, staged training, checkpoints that resume exactly.

One training step (:func:`training_step`):

1. Gather one object per category slot from the batch, sub-sample its points, and rotate them by a random
   0-15 degree noise rotation ``T_noise_obj`` (section 4.3).
2. Run the network. The canonical module sees the *noisy* points, so it predicts ``T_canon_noise``.
3. Build the translation targets from the predicted canonical origin (eq. 4.6-4.7):
   ``T_cam_canon = T_cam_obj @ inv(T_canon_noise @ T_noise_obj)``; its translation is the origin whose pixel
   the heatmap must mark and whose depth the z-map must hold (:func:`caret.dataset.dense_targets`).
4. The objective (eq. 4.17-4.20): ``L_seg + L_z + L_heat + alpha * SceneLoss + beta * CanonicalLoss +
   gamma * L_reg`` (the terms in m^2 times ``metric_loss_scale``, 1 in every preset). SceneLoss compares the
   noisy points under the predicted ``T_cam_canon @ T_canon_noise`` (rotation from the branch, translation from
   the targets) with their true camera positions, with SLoss for symmetric and PLoss for the other categories.

Epochs are a fixed number of frames drawn with a generator seeded by ``(seed, epoch)``, so a run resumed from
the checkpoint of epoch ``e`` continues exactly as an uninterrupted one (on the CPU).

The package's modules: :mod:`~caret.train.config` (:class:`TrainConfig`, :data:`PRESETS`, ``--set``),
:mod:`~caret.train.objective` (the losses and :func:`training_step`), :mod:`~caret.train.checkpoints` (save, load,
export) and :mod:`~caret.train.loop` (:func:`train`). Their public names are imported here: ``caret.train.X``.
"""

from caret.train.checkpoints import (
    CheckpointError,
    config_of,
    export_weights,
    foreign_checkpoint,
    load_checkpoint,
    run_logs,
    save_checkpoint,
    training_history,
)
from caret.train.config import (
    INFERENCE_FIELDS,
    LOSS_TERMS,
    PRESETS,
    TrainConfig,
    inference_override,
    override,
)
from caret.train.loop import (
    TrainingError,
    canonical_poses,
    distributed_context,
    epoch_indices,
    train,
)
from caret.train.objective import (
    StepResult,
    category_slots,
    gather_slots,
    naming_step,
    slot_masks,
    training_step,
)

__all__ = [
    "CheckpointError",
    "INFERENCE_FIELDS",
    "LOSS_TERMS",
    "PRESETS",
    "StepResult",
    "TrainConfig",
    "TrainingError",
    "canonical_poses",
    "category_slots",
    "config_of",
    "distributed_context",
    "epoch_indices",
    "export_weights",
    "foreign_checkpoint",
    "gather_slots",
    "inference_override",
    "load_checkpoint",
    "naming_step",
    "override",
    "run_logs",
    "save_checkpoint",
    "slot_masks",
    "train",
    "training_history",
    "training_step",
]
