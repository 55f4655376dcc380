"""Training samples: the dense targets at the network's output sizes, and the torch Datasets over stored frames
(:class:`PoseDataset`) or stored and fresh ones (:class:`MixedDataset`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from caret.dataset.layout import cache_dir, obj_ids_by_instance
from caret.dataset.reader import FrameStore, ModelInfo
from caret.dataset.writer import WorkerState, encode_image
from caret.io import read_json
from caret.scenes import SceneRenderer, choose_scene
from caret.shapes import CATEGORIES, Catalog, distractor_paths

# ---------------------------------------------------------------------------------------------
# Training targets
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TargetSizes:
    """Output sizes of the network's heads (thesis section 4.2.1) and the heatmap's Gaussian width."""

    seg: int = 128
    zmap: int = 64
    heatmap: int = 32
    heatmap_sigma: float = 1.0  # pixels of the heatmap


def resize_labels(labels: torch.Tensor, size: int) -> torch.Tensor:
    """(B, H, W) integer labels -> (B, size, size), sampling the nearest pixel centre."""
    return torch.nn.functional.interpolate(labels[:, None].float(), size=(size, size), mode="nearest-exact")[
        :, 0
    ].long()


def dense_targets(
    instance_mask: torch.Tensor,
    categories: torch.Tensor,
    origins_cam: torch.Tensor,
    K: torch.Tensor,
    num_categories: int = len(CATEGORIES),
    sizes: TargetSizes = TargetSizes(),
) -> dict[str, torch.Tensor]:
    """Segmentation, z-map and origin-heatmap targets for a batch, for given object origins.

    The origin is the point whose pixel the heatmap marks and whose depth the z-map holds: the object
    frame's origin for stored labels, or the *predicted canonical* origin during CaRET training (thesis
    eq. 4.6-4.7), which is why this is a batched torch function usable inside the training step.

    Args:
        instance_mask: (B, H, W) int64, index of the visible object per pixel, -1 elsewhere.
        categories: (B, M) int64 class ids (1..N) of the objects, 0 for padding.
        origins_cam: (B, M, 3) origins in the camera frame, metres.
        K: (B, 3, 3) intrinsics of the (H, W) image.
        num_categories: N.
        sizes: output sizes.

    Returns:
        ``seg`` (B, S, S) int64 class ids; ``zmap`` (B, N, Z, Z) float32 origin depth at the object's
        visible pixels (0 elsewhere); ``zmask`` (B, N, Z, Z) bool where ``zmap`` is defined; ``heatmap``
        (B, N, R, R) float32 Gaussians peaking at exactly 1 on the pixel of each projected origin
        (combined by maximum; an origin outside the image gives none).
    """
    B, H, W = instance_mask.shape
    device = instance_mask.device
    padded_cats = torch.cat(
        (torch.zeros(B, 1, dtype=torch.long, device=device), categories.long()), 1
    )  # index 0: background
    seg = padded_cats.gather(1, (resize_labels(instance_mask, sizes.seg) + 1).flatten(1)).view(B, sizes.seg, sizes.seg)

    small = resize_labels(instance_mask, sizes.zmap) + 1  # (B, Z, Z), 0 = background
    z_per_object = torch.cat((torch.zeros(B, 1, device=device), origins_cam[..., 2].float()), 1)
    z = z_per_object.gather(1, small.flatten(1)).view_as(small)
    cls = padded_cats.gather(1, small.flatten(1)).view_as(small)
    onehot = torch.nn.functional.one_hot(cls, num_categories + 1)[..., 1:].permute(0, 3, 1, 2).bool()  # (B, N, Z, Z)
    zmap = onehot * z[:, None]

    uvw = origins_cam.float() @ K.float().transpose(-1, -2)
    uv = uvw[..., :2] / uvw[..., 2:].clamp_min(1e-6)  # (B, M, 2) image pixels
    scale = torch.tensor([sizes.heatmap / W, sizes.heatmap / H], device=device)
    peak = torch.round((uv + 0.5) * scale - 0.5)  # the heatmap pixel containing the origin
    inside = (peak >= 0).all(-1) & (peak < sizes.heatmap).all(-1) & (uvw[..., 2] > 0) & (categories > 0)
    grid = torch.arange(sizes.heatmap, device=device, dtype=torch.float32)
    gx = torch.exp(-((grid - peak[..., 0:1]) ** 2) / (2 * sizes.heatmap_sigma**2))  # (B, M, R)
    gy = torch.exp(-((grid - peak[..., 1:2]) ** 2) / (2 * sizes.heatmap_sigma**2))
    blobs = gy[..., :, None] * gx[..., None, :] * inside[..., None, None]  # (B, M, R, R)
    owner = torch.nn.functional.one_hot(categories.long(), num_categories + 1)[..., 1:].float()  # (B, M, N)
    heatmap = (blobs[:, :, None] * owner[..., None, None]).amax(1)  # (B, N, R, R)
    return {"seg": seg, "zmap": zmap.float(), "zmask": onehot, "heatmap": heatmap}


# ---------------------------------------------------------------------------------------------
# torch Datasets
# ---------------------------------------------------------------------------------------------


def _to_sample(
    rgb: np.ndarray,
    instance_mask: np.ndarray,
    K: np.ndarray,
    annotations: Sequence[tuple[ModelInfo, np.ndarray, float]],
    max_objects: int,
    sizes: TargetSizes,
) -> dict[str, torch.Tensor]:
    """One training sample from a frame's arrays; annotations are ``(model, T_cam_obj, visib_fract)``."""
    M = max_objects
    P = max((m.points.shape[0] for m, _, _ in annotations), default=1)
    category = torch.zeros(M, dtype=torch.long)
    T = torch.eye(4).repeat(M, 1, 1)
    points = torch.zeros(M, P, 3)
    symmetric = torch.zeros(M, dtype=torch.bool)
    axis = torch.zeros(M, 3)
    axis[:, 2] = 1
    diameter = torch.zeros(M)
    obj_id = torch.zeros(M, dtype=torch.long)
    visib = torch.zeros(M)
    for j, (model, T_cam_obj, visib_fract) in enumerate(annotations[:M]):
        category[j] = model.class_id
        T[j] = torch.as_tensor(T_cam_obj, dtype=torch.float32)
        points[j, : model.points.shape[0]] = torch.from_numpy(model.points)
        symmetric[j] = model.symmetric
        axis[j] = torch.from_numpy(model.symmetry_axis)
        diameter[j] = model.diameter
        obj_id[j] = model.obj_id
        visib[j] = visib_fract
    K_t = torch.as_tensor(K, dtype=torch.float32)
    mask = torch.from_numpy(np.where(instance_mask < M, instance_mask, -1).astype(np.int64))
    targets = (
        {} if sizes is None else dense_targets(mask[None], category[None], T[None, :, :3, 3], K_t[None], sizes=sizes)
    )
    return {
        "image": torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))).float() / 255.0,
        "K": K_t,
        "valid": category > 0,
        "category": category,
        "T_cam_obj": T,
        "points": points,
        "symmetric": symmetric,
        "symmetry_axis": axis,
        "diameter": diameter,
        "obj_id": obj_id,
        "visib_fract": visib,
        "instance_mask": mask.to(torch.int16),  # compact: DataLoader workers pass every sample through shared memory
        **{k: v[0] for k, v in targets.items()},
    }


class PoseDataset(torch.utils.data.Dataset):
    """Training samples from a stored split: the image, masks, poses, ``K``, the instances' points, and
    the segmentation / z-map / heatmap targets at the network's output sizes (for the object origins).

    Each item is a dict of tensors (objects padded to ``max_objects``; ``valid`` says which are real):
    ``image`` (3, H, W) float32 in [0, 1]; ``K`` (3, 3); ``category`` (M,) class ids; ``T_cam_obj``
    (M, 4, 4); ``points`` (M, P, 3) object-frame surface points, metres; ``symmetry_axis`` (M, 3) (object frame; z
    where there is no symmetry); ``symmetric``, ``diameter``,
    ``obj_id``, ``visib_fract`` (M,); ``instance_mask`` (H, W) int16 (-1 = none); ``seg`` (128, 128); ``zmap``,
    ``zmask`` (N, 64, 64); ``heatmap`` (N, 32, 32). Images are not augmented here: the training step does
    that on whole batches (:mod:`caret.augment`).

    Args:
        root: dataset folder.
        split: split folder name.
        sizes: target sizes; ``None`` leaves out ``seg``, ``zmap``, ``zmask`` and ``heatmap`` (the training
            step builds them itself, for the predicted canonical origin).
        expect: settings the split must have been written with (see :class:`FrameStore`).
    """

    def __init__(
        self, root: str | Path, split: str, sizes: TargetSizes | None = TargetSizes(), expect: dict | None = None
    ):
        self.store = FrameStore(root, split, expect)
        self.sizes = sizes
        self.max_objects = self.store.spec.scene.per_category * len(CATEGORIES)

    def __len__(self) -> int:
        return len(self.store)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        store = self.store
        annotations = [(store.models[a.obj_id], a.T_cam_obj, a.visib_fract) for a in store.annotations(index)]
        return _to_sample(
            store.rgb(index), store.instance_mask(index), store.K(index), annotations, self.max_objects, self.sizes
        )


class MixedDataset(torch.utils.data.Dataset):
    """Stored frames mixed with frames rendered on the fly (thesis section 4.1.2).

    Item ``i`` is a fresh frame with probability ``fresh_fraction``, decided by ``(seed, epoch, i)``;
    fresh frames are drawn with the stored split's settings but from their own stream of seeds, so they
    never repeat a stored frame. Call :meth:`set_epoch` at the start of each epoch for new fresh frames
    (with DataLoader workers, do not use ``persistent_workers=True``: they would keep the epoch they
    started with). Fresh RGB goes through the same JPEG encoding as stored frames, so the two sources do
    not differ systematically. Rendering takes about 0.1-0.2 s a frame: use DataLoader workers, and a small
    fraction on a CPU.

    Args:
        stored: the stored split.
        fresh_fraction: share of items rendered on the fly, in [0, 1].
        seed: seed of the mixing and of the fresh frames.
    """

    def __init__(self, stored: PoseDataset, fresh_fraction: float, seed: int = 0):
        if not 0.0 <= fresh_fraction <= 1.0:
            raise ValueError(f"fresh_fraction must be in [0, 1], got {fresh_fraction}")
        self.stored = stored
        self.fresh_fraction = fresh_fraction
        self.seed = seed
        self.epoch = 0
        self._state: WorkerState | None = None

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_state": None}  # a pybullet client does not travel to worker processes

    def __len__(self) -> int:
        return len(self.stored)

    def is_fresh(self, index: int) -> bool:
        return bool(np.random.default_rng([self.seed, self.epoch, int(index), 1]).random() < self.fresh_fraction)

    def _worker_state(self) -> WorkerState:
        if self._state is None:  # built lazily, once per DataLoader worker process
            store = self.stored.store
            catalog = Catalog(**read_json(store.root / "dataset.json")["catalog"])
            spec = store.spec
            self._state = WorkerState(
                spec,
                store.split_dir,
                {c: catalog.instances(spec.instances, c) for c in CATEGORIES},
                distractor_paths(),
                obj_ids_by_instance(catalog),
                SceneRenderer(spec.scene, cache_dir=cache_dir(store.root)),
            )
        return self._state

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not self.is_fresh(index):
            return self.stored[index]
        state = self._worker_state()
        rng = np.random.default_rng([self.seed, self.epoch, int(index), 2])
        instances, distractors = choose_scene(rng, state.pool, state.distractors, state.spec.scene)
        frame = state.renderer.render(instances, distractors, rng)
        models = self.stored.store.models
        annotations = [(models[state.obj_ids[o.instance_id]], o.T_cam_obj, o.visib_fract) for o in frame.objects]
        rgb = cv2.cvtColor(
            cv2.imdecode(
                np.frombuffer(encode_image(cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR), ".jpg"), np.uint8),
                cv2.IMREAD_COLOR,
            ),
            cv2.COLOR_BGR2RGB,
        )
        return _to_sample(
            rgb, frame.instance_mask.astype(np.int64), frame.K, annotations, self.stored.max_objects, self.stored.sizes
        )
