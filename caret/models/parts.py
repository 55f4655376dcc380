"""The networks' building blocks: the RefineNet-style backbone, the fine heads, PointNet, the canonical module, RoI pooling and the RoI rotation branch."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from caret.blocks import BasicBlock, conv3x3
from caret.geometry import make_transform
from caret.models.config import CaretConfig
from caret.rotations import get_representation

# ---------------------------------------------------------------------------------------------
# Building blocks
# ---------------------------------------------------------------------------------------------


class Encoder(nn.Module):
    """A small ResNet: ``(B, 3, H, W) ->`` features at 1/4, 1/8, 1/16 and 1/32 of the input size."""

    def __init__(self, width: int):
        super().__init__()
        w = width
        self.stem = nn.Sequential(conv3x3(3, w, 2), nn.BatchNorm2d(w), nn.ReLU(inplace=True))  # 1/2
        self.stages = nn.ModuleList(
            [
                nn.Sequential(BasicBlock(w, w, 2), BasicBlock(w, w)),  # 1/4
                nn.Sequential(BasicBlock(w, 2 * w, 2), BasicBlock(2 * w, 2 * w)),  # 1/8
                nn.Sequential(BasicBlock(2 * w, 4 * w, 2), BasicBlock(4 * w, 4 * w)),  # 1/16
                nn.Sequential(BasicBlock(4 * w, 8 * w, 2), BasicBlock(8 * w, 8 * w)),  # 1/32
            ]
        )
        self.channels = (w, 2 * w, 4 * w, 8 * w)

    def forward(self, images: Tensor) -> list[Tensor]:
        return self.features(images)[1]

    def features(self, images: Tensor) -> tuple[Tensor, list[Tensor]]:
        """The stem's output (B, w, H/2, W/2) and the four stages' features."""
        x = stem = self.stem(images)
        features = []
        for stage in self.stages:
            x = stage(x)
            features.append(x)
        return stem, features


class ResidualConvUnit(nn.Module):
    """RefineNet's RCU: ``x + conv(relu(conv(relu(x))))``."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class ChainedResidualPool(nn.Module):
    """RefineNet's chained residual pooling: context from growing windows, added back to the input."""

    def __init__(self, channels: int, stages: int = 2):
        super().__init__()
        self.convs = nn.ModuleList(nn.Conv2d(channels, channels, 3, padding=1, bias=False) for _ in range(stages))

    def forward(self, x: Tensor) -> Tensor:
        x = F.relu(x)
        path, out = x, x
        for conv in self.convs:
            path = conv(F.max_pool2d(path, 5, stride=1, padding=2))
            out = out + path
        return out


class RefineBlock(nn.Module):
    """One RefineNet unit: adapt each input (conv + 2 RCUs), fuse at the finest resolution, pool, RCU."""

    def __init__(self, in_channels: tuple[int, ...], channels: int):
        super().__init__()
        self.adapt = nn.ModuleList(
            nn.Sequential(
                nn.Conv2d(c, channels, 3, padding=1, bias=False), ResidualConvUnit(channels), ResidualConvUnit(channels)
            )
            for c in in_channels
        )
        self.fuse = nn.ModuleList(nn.Conv2d(channels, channels, 3, padding=1, bias=False) for _ in in_channels)
        self.pool = ChainedResidualPool(channels)
        self.out = ResidualConvUnit(channels)

    def forward(self, *inputs: Tensor) -> Tensor:
        size = max((x.shape[-2:] for x in inputs), key=lambda s: s[0])
        fused = 0
        for x, adapt, fuse in zip(inputs, self.adapt, self.fuse):
            y = fuse(adapt(x))
            fused = fused + (
                y if y.shape[-2:] == size else F.interpolate(y, size=size, mode="bilinear", align_corners=False)
            )
        return self.out(self.pool(fused))


class RefineNetBackbone(nn.Module):
    """Encoder + cascaded refinement from 1/32 to 1/4: ``(B, 3, H, W) -> (B, C, H/4, W/4)``."""

    def __init__(self, width: int, channels: int):
        super().__init__()
        self.encoder = Encoder(width)
        c1, c2, c3, c4 = self.encoder.channels
        self.refine4 = RefineBlock((c4,), channels)
        self.refine3 = RefineBlock((c3, channels), channels)
        self.refine2 = RefineBlock((c2, channels), channels)
        self.refine1 = RefineBlock((c1, channels), channels)

    def forward(self, images: Tensor) -> Tensor:
        return self.features(images)[0]

    def features(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """The refined features (B, C, H/4, W/4) and the encoder's stem output (B, w, H/2, W/2)."""
        stem, (f1, f2, f3, f4) = self.encoder.features(images)
        x = self.refine4(f4)
        x = self.refine3(f3, x)
        x = self.refine2(f2, x)
        return self.refine1(f1, x), stem


class FineHead(nn.Module):
    """A correction at H/2 of the foreground's logits and offsets (``CaretConfig.fine_head``):
    ``features (B, C, H/4, W/4)``, ``stem (B, w, H/2, W/2) -> (B, 4, H/2, W/2)``, 2 logits then 2 offsets.

    The features are narrowed to ``w`` channels at H/4 (a 1 x 1 convolution commutes with the bilinear upsampling,
    so it is done where it is cheap), upsampled, and read beside the stem by two 3 x 3 convolutions. The last layer
    starts at zero, so the head adds nothing until it is trained.
    """

    def __init__(self, channels: int, stem_channels: int):
        super().__init__()
        w = stem_channels
        self.narrow = nn.Conv2d(channels, w, 1)
        self.refine = nn.Sequential(
            nn.Conv2d(2 * w, 2 * w, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(2 * w, 2 * w, 3, padding=1),
            nn.ReLU(inplace=True), nn.Conv2d(2 * w, 4, 1),
        )  # fmt: skip
        nn.init.zeros_(self.refine[-1].weight)
        nn.init.zeros_(self.refine[-1].bias)

    def forward(self, features: Tensor, stem: Tensor) -> Tensor:
        narrow = F.interpolate(self.narrow(features), size=stem.shape[-2:], mode="bilinear", align_corners=False)
        return self.refine(torch.cat((narrow, stem), 1))


class PointNet(nn.Module):
    """Vanilla PointNet: a shared per-point MLP and max-pooling, ``(..., P, 3) -> (..., F)``."""

    def __init__(self, features: int):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(3, 64), nn.ReLU(inplace=True), nn.Linear(64, 128), nn.ReLU(inplace=True), nn.Linear(128, features)
        )  # fmt: skip

    def forward(self, points: Tensor) -> Tensor:
        return self.mlp(points).amax(-2)


def _identity_output(layer: nn.Linear, rotation: str, extra: int = 0) -> None:
    """Start a rotation head near the identity: small weights, the identity's representation as bias."""
    rep = get_representation(rotation)
    with torch.no_grad():
        layer.weight.mul_(0.01)
        layer.bias.zero_()
        layer.bias[: rep.dim] = rep.from_matrix(torch.eye(3))


class CanonicalModule(nn.Module):
    """MLP(signature) -> rotation representation + 3 translation parameters = ``T_canon_obj`` (eq. 4.16).

    Starts at the identity (the canonical frame is the authoring frame until it learns otherwise).
    """

    def __init__(self, config: CaretConfig):
        super().__init__()
        self.rep = get_representation(config.rotation)
        self.mlp = nn.Sequential(
            nn.Linear(config.point_features, config.hidden), nn.ReLU(inplace=True),
            nn.Linear(config.hidden, config.hidden), nn.ReLU(inplace=True),
            nn.Linear(config.hidden, self.rep.dim + 3),
        )  # fmt: skip
        _identity_output(self.mlp[-1], config.rotation)

    def forward(self, signature: Tensor) -> Tensor:
        out = self.mlp(signature).float()  # the map to SO(3) in float32, also under bf16 autocast
        return make_transform(self.rep.to_matrix(out[..., : self.rep.dim]), out[..., self.rep.dim :])


def roi_align(features: Tensor, boxes: Tensor, size: int) -> Tensor:
    """Bilinear RoI-align (one sample per output cell), without torchvision.

    Args:
        features: (B, C, H, W).
        boxes: (B, N, 4) ``[x0, y0, x1, y1]`` as fractions of the image's width and height (edges, not pixel
            centres: ``[0, 0, 1, 1]`` is the whole map).
        size: output side S.

    Returns:
        (B, N, C, S, S) features.
    """
    B, N = boxes.shape[:2]
    steps = (torch.arange(size, device=features.device, dtype=features.dtype) + 0.5) / size  # (S,)
    x = boxes[..., 0:1] + (boxes[..., 2:3] - boxes[..., 0:1]) * steps  # (B, N, S)
    y = boxes[..., 1:2] + (boxes[..., 3:4] - boxes[..., 1:2]) * steps
    grid = torch.stack((x[:, :, None, :].expand(B, N, size, size), y[:, :, :, None].expand(B, N, size, size)), -1)
    grid = (grid * 2 - 1).reshape(B, N * size, size, 2)  # grid_sample's [-1, 1], align_corners=False
    sampled = F.grid_sample(features, grid.to(features.dtype), mode="bilinear", align_corners=False)  # (B, C, N*S, S)
    return sampled.reshape(B, -1, N, size, size).permute(0, 2, 1, 3, 4)


def normalised_boxes(boxes: Tensor, width: int, height: int) -> Tensor:
    """Inclusive pixel boxes ``[x0, y0, x1, y1]`` of a (height, width) map -> edge fractions for :func:`roi_align`."""
    scale = boxes.new_tensor([width, height, width, height])
    return (boxes + boxes.new_tensor([0.0, 0.0, 1.0, 1.0])) / scale


class RotationBranch(nn.Module):
    """One category's rotation head (thesis Fig. 4.8): RoI features -> VGG-like stack -> MLP with the signature."""

    def __init__(self, config: CaretConfig, in_channels: int):
        super().__init__()
        b = config.branch_channels
        layers, size, c = [], config.roi_size, in_channels
        while size > 4:  # 3x3 convolutions, then a stride-2 convolution, until 4 x 4
            layers += [
                nn.Conv2d(c, b, 3, padding=1),
                nn.ReLU(inplace=True),
                nn.Conv2d(b, b, 3, stride=2, padding=1),
                nn.ReLU(inplace=True),
            ]
            c, size = b, size // 2
        self.features = nn.Sequential(*layers, nn.Flatten())
        self.image_mlp = nn.Sequential(nn.Linear(c * 16, config.hidden), nn.ReLU(inplace=True))
        self.rep = get_representation(config.rotation)
        self.head = nn.Sequential(
            nn.Linear(config.hidden + config.point_features, config.hidden), nn.ReLU(inplace=True), nn.Linear(config.hidden, self.rep.dim)
        )  # fmt: skip
        _identity_output(self.head[-1], config.rotation)

    def forward(self, rois: Tensor, signature: Tensor) -> Tensor:
        image = self.image_mlp(self.features(rois))  # (B, hidden)
        return self.rep.to_matrix(self.head(torch.cat((image, signature), -1)).float())  # (B, 3, 3), float32
