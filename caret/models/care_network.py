"""CaRE (thesis section 5.1): one category's rotation from an image and the object's points."""

from __future__ import annotations

from dataclasses import replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from caret.models.config import CaretConfig
from caret.models.parts import CanonicalModule, Encoder, PointNet, RotationBranch


class CaRE(nn.Module):
    """Rotation only (thesis section 5.1): ``images (B, 3, H, W)``, ``points (B, P, 3)`` -> rotations.

    Its own encoder reads the whole image (the object sits at a fixed place); the canonical module and one
    rotation branch as in CaRET. Outputs: ``T_canon_obj`` (B, 4, 4), ``R_cam_canon`` (B, 3, 3) and
    ``R_cam_obj = R_cam_canon @ R_canon_obj`` (B, 3, 3).
    """

    def __init__(self, config: CaretConfig = CaretConfig(num_categories=1)):
        super().__init__()
        self.config = config
        self.encoder = Encoder(config.width)
        self.pointnet = PointNet(config.point_features)
        self.canonical = CanonicalModule(config) if config.canonical else None
        self.branch = RotationBranch(replace(config, roi_size=self.PATCH), self.encoder.channels[-1])

    PATCH = 8  # the encoder's last features are pooled to 8 x 8 (a 256 x 256 image gives exactly that)

    def forward(self, images: Tensor, points: Tensor) -> dict[str, Tensor]:
        features = self.encoder(images)[-1]  # (B, 8w, H/32, W/32)
        patch = F.adaptive_avg_pool2d(features, self.PATCH)
        signature = self.pointnet(points)
        if self.canonical is not None:
            T_canon_obj = self.canonical(signature)
        else:
            T_canon_obj = torch.eye(4, device=images.device, dtype=signature.dtype).expand(points.shape[0], 4, 4)
        R_cam_canon = self.branch(patch, signature)
        return {
            "T_canon_obj": T_canon_obj,
            "R_cam_canon": R_cam_canon,
            "R_cam_obj": R_cam_canon @ T_canon_obj[..., :3, :3],
        }
