"""CaRE (thesis section 5.1): one category's rotation from an image and the object's points."""

from __future__ import annotations

from dataclasses import replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from caret.crop_rotation import CropRotationConfig, CropRotationNet
from caret.models.config import CaretConfig
from caret.models.parts import CanonicalModule, Encoder, PointNet, RotationBranch


class CaRE(nn.Module):
    """Rotation only (thesis section 5.1): ``images (B, 3, H, W)``, ``points (B, P, 3)`` -> rotations.

    The canonical module as in CaRET, and one rotation branch that reads the whole image (the object sits at a
    fixed place on the optical axis):

    * ``config.rotation_input == "roi"`` (the thesis): its own encoder, pooled to an 8 x 8 patch, and CaRET's
      rotation branch (an MLP on the patch and the point signature, ending in ``config.rotation``);
    * ``"crop"``: CaRET's crop rotation branch (:class:`caret.crop_rotation.CropRotationNet`, the ``cpu`` preset's)
      with the image as its crop (``config.crop.crop_size`` must be the image side; no mask channel: the
      background is empty): with ``config.crop.bins`` anchors it scores every anchor rotation and refines each by a
      residual (:func:`caret.care.care_step` trains the scores by cross-entropy). An object on the optical axis
      has the same allocentric and egocentric rotation, so the branch's output is ``R_cam_canon`` as it is.

    Outputs: ``T_canon_obj`` (B, 4, 4), ``R_cam_canon`` (B, 3, 3) and ``R_cam_obj = R_cam_canon @ R_canon_obj``
    (B, 3, 3); with ``"crop"`` also the branch's hypotheses ``R_hypotheses`` (B, K, 3, 3) and their ``score``
    (B, K).
    """

    def __init__(self, config: CaretConfig = CaretConfig(num_categories=1)):
        super().__init__()
        self.config = config
        crop = config.rotation_input == "crop"
        self.encoder = None if crop else Encoder(config.width)  # built in this order: the seeded weights stay the same
        self.pointnet = PointNet(config.point_features)
        self.canonical = CanonicalModule(config) if config.canonical else None
        if crop:
            self.branch, self.crop_branch = None, CropRotationNet(care_crop_config(config))
        else:
            self.branch = RotationBranch(replace(config, roi_size=self.PATCH), self.encoder.channels[-1])
            self.crop_branch = None

    PATCH = 8  # the encoder's last features are pooled to 8 x 8 (a 256 x 256 image gives exactly that)

    def forward(self, images: Tensor, points: Tensor) -> dict[str, Tensor]:
        signature = self.pointnet(points)  # (B, F)
        if self.canonical is not None:
            T_canon_obj = self.canonical(signature)
        else:
            T_canon_obj = torch.eye(4, device=images.device, dtype=signature.dtype).expand(points.shape[0], 4, 4)
        extra = {}
        if self.crop_branch is not None:
            side = self.crop_branch.config.crop_size
            if tuple(images.shape[-2:]) != (side, side):
                raise ValueError(
                    f"CaRE's crop branch reads {side} x {side} images, got {tuple(images.shape[-2:])}: "
                    "set model.crop.crop_size to the image side"
                )
            category = torch.zeros(images.shape[0], dtype=torch.long, device=images.device)
            out = self.crop_branch(images, category, signature)
            R_cam_canon = CropRotationNet.best(out)
            extra = {"R_hypotheses": out["R"], "score": out["score"]}
        else:
            features = self.encoder(images)[-1]  # (B, 8w, H/32, W/32)
            R_cam_canon = self.branch(F.adaptive_avg_pool2d(features, self.PATCH), signature)
        return {
            "T_canon_obj": T_canon_obj,
            "R_cam_canon": R_cam_canon,
            "R_cam_obj": R_cam_canon @ T_canon_obj[..., :3, :3],
            **extra,
        }


def care_crop_config(config: CaretConfig) -> CropRotationConfig:
    """The crop branch of a CaRE with ``rotation_input == "crop"``: ``config.crop`` for one category, reading the
    RGB image alone (no mask channel, no classifier) and, with ``config.crop_signature``, the point signature.

    The image is the crop, so the crop-making settings (``context``, ``jitter``, ``inplane_deg``, ``allocentric``) do
    not apply; CaRE's own in-plane augmentation is ``CareTrainConfig.inplane_deg``.

    Raises:
        ValueError: several hypotheses without anchors (``bins=0, hypotheses > 1``): CaRE trains one regressed
            rotation or the anchors' scores, not the hypotheses' winner-takes-all.
    """
    if not config.crop.bins and config.crop.hypotheses > 1:
        raise ValueError(
            f"CaRE's crop branch takes bins > 0 (anchors) or hypotheses=1 (one 6D rotation), "
            f"not {config.crop.hypotheses} hypotheses without anchors"
        )
    return replace(
        config.crop,
        num_categories=1,
        masked=False,
        unmasked=False,
        signature_features=config.point_features if config.crop_signature else 0,
        classify=False,
        reject=False,
        namer=False,
        mask_head=False,
    )
