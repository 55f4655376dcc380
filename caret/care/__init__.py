"""CaRE: the rotation-only experiments of thesis section 5.1, at CPU scale.

CaRE (:class:`caret.models.CaRE`) predicts the rotation of one category's objects from an image:
``R_cam_obj = R_cam_canon @ R_canon_obj``, with ``R_canon_obj`` from the canonical module (PointNet + MLP on
the object's points) and ``R_cam_canon`` from an image encoder plus the point signature. The thesis trains it
on drills rendered against a white background, at a fixed position, in uniformly random orientations, without
occlusion, with ``PLoss + beta * CanonicalLoss`` (eq. 2.2, 4.3-4.4), and compares rotation representations
(Fig. 5.1), the weight beta (Fig. 5.3) and the accuracy on unknown drills (Fig. 5.4).

This package holds every piece of that, so that notebook 06 only calls it (:mod:`~caret.care.data`,
:mod:`~caret.care.training`, :mod:`~caret.care.runs`; their public names are imported here, ``caret.care.X``):

* data: :class:`CareDataConfig` -> :func:`build_care_dataset` renders ``count`` frames of single instances
  of one category from a catalog split (:mod:`caret.shapes`) with :meth:`caret.scenes.SceneRenderer.render_posed`
  and caches them as one ``.npz`` file, written atomically and reloaded when its settings match
  (:class:`CareData`); frame ``k`` depends only on ``(seed, k)``. Rotations are uniform on SO(3), or (for
  CPU-sized experiments) views within ``max_angle_deg`` of a nominal view of the category's design frame.
* training: :class:`CareTrainConfig` -> :func:`train_care` (Adam, fixed epochs, a per-epoch log of PLoss,
  CanonicalLoss, validation rotation error and ADD accuracy, canonical agreement of the training instances),
  seeded and deterministic on the CPU, optionally with the thesis's point noise, in-plane image rotations
  (:func:`rotate_images`) and bf16 autocast; :func:`run_or_load` caches a run (log + state dict) in a folder.
* evaluation: :func:`predict_rotations`, :func:`evaluate_rotations`, :func:`rotation_metrics` (rotation error,
  ADD < 0.1 d), :func:`canonical_transforms` and :func:`canonical_agreement` (do the instances agree in the
  canonical frame?). They are named apart from :func:`caret.evaluate.predict` and :func:`caret.evaluate.evaluate`,
  which read CaRET's full poses from a dataset's frames.

**The fixed position.** Every frame puts the object's *centre* ``c`` (the mean of its surface points, in its
authoring frame) at the same camera-frame point ``p = (0, 0, distance)``, and turns the object about it:
``T_cam_obj = [R_cam_obj | p - R_cam_obj c]``. The translation is known, so a rotation estimate ``R`` is
scored as the pose ``[R | p - R c]`` (the centre stays put): the ADD of that pose is
``mean_x |(R - R_cam_obj)(x - c)|``, and the training loss is PLoss on the centred points,
``1/2m sum_x |(R - R_cam_obj)(x - c)|^2``, which is PoseCNN's loss of that same pose. Both are therefore
independent of where the mesh's creator put the authoring origin.

**CanonicalLoss in a batch.** A batch holds several frames of the same instance. Pairs of one instance with
itself would add zeros (without point noise its ``T_canon_obj`` is the same), so the loss is taken over the
*distinct* instances of the batch (the first frame of each). It is computed and logged at every step, also at
``beta = 0``, where it does not reach the gradient. CaRE's PLoss cannot see the canonical translation (the
centred points do not depend on it), so at ``beta = 0`` that translation is left wherever the network puts it;
the log therefore also holds a *centred* CanonicalLoss (each instance's points centred on ``c`` before its
canonical rotation), which measures whether the canonical *rotations* agree, and the gauge-free angle between
the learned frames and the category's design frame (:func:`caret.canonical.frame_disagreement`).

Frames follow ``docs/conventions.md``: ``x_a = T_a_b @ x_b``; ``obj`` is the instance's authoring frame (the
frame of its mesh), ``cam`` the OpenCV camera; points are rows ``(..., N, 3)``, metres.
"""

from caret.care.data import (
    CAMERA_HEIGHT,
    DATA_FORMAT,
    NOMINAL_VIEW,
    CareData,
    CareDataConfig,
    CareDataError,
    build_care_dataset,
    camera_pose,
    frame_generator,
    load_care_dataset,
    render_frame,
)
from caret.care.runs import (
    RUN_FORMAT,
    CareRun,
    run_or_load,
)
from caret.care.training import (
    LOG_KEYS,
    PRESETS,
    CarePreset,
    CareTrainConfig,
    canonical_agreement,
    canonical_transforms,
    care_step,
    centred_canonical_loss,
    evaluate_rotations,
    log_curve,
    pivot_poses,
    predict_rotations,
    rotate_images,
    rotation_about_optical_axis,
    rotation_metrics,
    train_care,
)

__all__ = [
    "CAMERA_HEIGHT",
    "CareData",
    "CareDataConfig",
    "CareDataError",
    "CarePreset",
    "CareRun",
    "CareTrainConfig",
    "DATA_FORMAT",
    "LOG_KEYS",
    "NOMINAL_VIEW",
    "PRESETS",
    "RUN_FORMAT",
    "build_care_dataset",
    "camera_pose",
    "canonical_agreement",
    "canonical_transforms",
    "care_step",
    "centred_canonical_loss",
    "evaluate_rotations",
    "frame_generator",
    "load_care_dataset",
    "log_curve",
    "pivot_poses",
    "predict_rotations",
    "render_frame",
    "rotate_images",
    "rotation_about_optical_axis",
    "rotation_metrics",
    "run_or_load",
    "train_care",
]
