"""CaRET, CaRE and the baseline: the networks of the thesis (sections 4.2 and 5.1), trained from scratch.

CaRET has two stages (thesis Fig. 4.6):

1. A RefineNet-style backbone (a small ResNet-like encoder at four scales, multi-path refinement with residual
   conv units, multi-resolution fusion and chained residual pooling; section 2.6) with three heads: class
   segmentation ``(N + 1) x 128 x 128``, z-map ``N x 64 x 64`` and origin heatmap ``N x 32 x 32``.
2. A PointNet over each object's surface points gives a shape signature. The canonical module (an MLP on the
   signature) predicts ``T_canon_obj``; a rotation branch per category (RoI-aligned backbone features, a
   VGG-like stack with stride-2 convolutions, then an MLP that also sees the signature) predicts
   ``R_cam_canon``. The translation comes from the heatmap and z-map (:mod:`caret.decode`).

CaRE (section 5.1) predicts rotation only, from its own image encoder. The baseline is CaRET without the
canonical module (``T_canon_obj = I``). There are no ImageNet weights here: everything trains from scratch.

The package's modules: :mod:`~caret.models.config` (:class:`CaretConfig`), :mod:`~caret.models.parts` (the
building blocks), :mod:`~caret.models.caret_network` (:class:`CaRET`, the baseline, :func:`crop_inputs`) and
:mod:`~caret.models.care_network` (:class:`CaRE`). Their public names are imported here: ``caret.models.X``.
"""

from caret.models.care_network import (
    CaRE,
)
from caret.models.caret_network import (
    CaRET,
    baseline,
    crop_inputs,
    parameter_count,
)
from caret.models.config import (
    SPLIT_MIN_PART,
    SPLIT_MIN_SEPARATION,
    CaretConfig,
)
from caret.models.parts import (
    CanonicalModule,
    ChainedResidualPool,
    Encoder,
    FineHead,
    PointNet,
    RefineBlock,
    RefineNetBackbone,
    ResidualConvUnit,
    RotationBranch,
    normalised_boxes,
    roi_align,
)

__all__ = [
    "CaRE",
    "CaRET",
    "CanonicalModule",
    "CaretConfig",
    "ChainedResidualPool",
    "Encoder",
    "FineHead",
    "PointNet",
    "RefineBlock",
    "RefineNetBackbone",
    "ResidualConvUnit",
    "RotationBranch",
    "SPLIT_MIN_PART",
    "SPLIT_MIN_SEPARATION",
    "baseline",
    "crop_inputs",
    "normalised_boxes",
    "parameter_count",
    "roi_align",
]
