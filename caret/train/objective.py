"""The objective (thesis eq. 4.17-4.20) and one optimisation step: :func:`training_step`, :func:`naming_step`."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.nn.parallel import DistributedDataParallel

from caret.augment import camera_noise, rotate_points_noise
from caret.crop_rotation import branch_loss
from caret.crops import encode_translation, object_extent
from caret.dataset import TargetSizes, dense_targets, resize_labels
from caret.geometry import apply_transform, invert_transform, make_transform, rotation_of, translation_of
from caret.instances import candidate_labels, centre_targets, centroid_offsets, match_to_truth
from caret.losses import canonical_loss, focal_loss, origin_surface_penalty, scene_loss
from caret.models import CaRET, crop_inputs
from caret.runtime import autocast
from caret.train.config import LOSS_TERMS, TrainConfig


def category_slots(category: Tensor, num_categories: int) -> tuple[Tensor, Tensor]:
    """For each category, the first object of that category in each sample.

    Args:
        category: (B, M) class ids (1..N, 0 for padding).
        num_categories: N.

    Returns:
        ``index`` (B, N) into the M objects (0 where absent) and ``present`` (B, N) bool.
    """
    wanted = torch.arange(1, num_categories + 1, device=category.device)
    match = category[:, None, :] == wanted[None, :, None]  # (B, N, M)
    present = match.any(-1)
    index = match.float().argmax(-1)
    return index, present


def slot_masks(instance_mask: Tensor, index: Tensor, present: Tensor) -> Tensor:
    """The true mask of each category slot's object: ``instance_mask`` (B, H, W) annotation index per pixel (-1
    none), ``index``, ``present`` (B, N) from :func:`category_slots` -> (B, N, H, W) bool (empty where absent)."""
    return (instance_mask.long()[:, None] == index[..., None, None]) & present[..., None, None]


def gather_slots(x: Tensor, index: Tensor) -> Tensor:
    """Each category slot's row of a per-object tensor: ``x[b, index[b, n]]`` for (B, M, ...) ``x`` and the
    (B, N) ``index`` of :func:`category_slots` -> (B, N, ...)."""
    shape = index.shape + x.shape[2:]
    return x.gather(1, index.reshape(*index.shape, *([1] * (x.dim() - 2))).expand(shape))


def _subsample(points: Tensor, count: int, generator: torch.Generator) -> Tensor:
    """The same random ``count`` of the P points for every object: (..., P, 3) -> (..., count, 3)."""
    P = points.shape[-2]
    if count >= P:
        return points
    keep = torch.randperm(P, generator=generator)[:count].to(points.device)
    return points[..., keep, :]


@dataclass
class StepResult:
    loss: Tensor
    terms: dict[str, float] = field(default_factory=dict)


def training_step(
    model: CaRET,
    batch: dict[str, Tensor],
    config: TrainConfig,
    generator: torch.Generator,
    first_stage_only: bool = False,
    crop_masks: str | None = None,
    branches_only: bool = False,
) -> StepResult:
    """The loss of one batch (see the module docstring); call ``.loss.backward()`` on the result.

    Args:
        model: a :class:`caret.models.CaRET`.
        batch: a collated batch of :class:`caret.dataset.PoseDataset` samples, on the model's device.
        config: loss weights and noise settings.
        generator: CPU generator for the point sub-sampling and the noise.
        first_stage_only: only the segmentation, offset, z-map and heatmap losses (staged training); the
            branches do not run, so their BatchNorm statistics stay as they are.
        crop_masks: where the crops come from in this step (``None``: ``config.crop_masks``; the training loop
            passes ``"true"`` during ``config.true_crop_epochs``).
        branches_only: only the crop branches' losses (rotation, translation, category; ``config.branch_epochs``):
            the first stage runs only to find the objects where ``crop_masks`` asks for them, without gradients.
    """
    crop_masks = crop_masks or config.crop_masks
    net = model.module if isinstance(model, DistributedDataParallel) else model
    N = net.config.num_categories
    device = batch["image"].device
    images = _step_images(batch, config, generator)
    index, present = category_slots(batch["category"], N)
    points = _subsample(
        gather_slots(batch["points"], index), config.num_points, generator
    )  # (B, N, P, 3), object frames
    T_cam_obj = gather_slots(batch["T_cam_obj"], index)  # (B, N, 4, 4)
    if config.point_noise_deg > 0:
        noisy, T_noise_obj = rotate_points_noise(
            points.cpu(), max_angle_deg=config.point_noise_deg, generator=generator
        )
        noisy, T_noise_obj = noisy.to(device), T_noise_obj.to(device)
    else:
        noisy, T_noise_obj = points, torch.eye(4, device=device).expand(*points.shape[:2], 4, 4)

    crops = reject_crops = None
    if net.config.rotation_input == "crop" and not first_stage_only:  # ground-truth masks, jittered boxes, rolled crops
        owner = slot_masks(batch["instance_mask"], index, present)  # (B, N, H, W)
        if crop_masks == "predicted":  # the crops the branches will see at test time
            first = _first_stage_outputs(net, images, config)
            with torch.no_grad(), autocast(device, config.precision):  # named as at test time
                owner = (
                    net.object_masks(images.float(), first, batch["K"], N) & present[..., None, None]
                )  # (B, N, H/2, W/2)
        elif crop_masks == "matched":  # the model's own objects, each with the labels of the truth it covers
            first = _first_stage_outputs(net, images, config)
            candidates, valid = net.candidates(first, N)
            truth = F.interpolate(owner.float(), size=candidates.shape[-2:], mode="nearest-exact") > 0.5
            owner, _, claimed = match_to_truth(candidates, truth)  # (B, N, H/2, W/2)
            if net.config.crop.reject:  # the candidates on no annotated object at all
                every = _annotation_masks(batch, candidates.shape[-1])  # (B, M, H/2, W/2)
                unclaimed = (
                    valid & ~claimed & ~match_to_truth(candidates, every)[2]
                )  # (B, N + 2): distractors, fragments, duplicates
                if bool(unclaimed.any()):
                    reject_crops = crop_inputs(images.float(), candidates, batch["K"], net.config.crop, generator)[0][
                        unclaimed
                    ]
        crops = crop_inputs(images.float(), owner, batch["K"], net.config.crop, generator, repeats=config.crop_repeats)
    with autocast(device, config.precision):
        out = model(
            images,
            noisy,
            crops=crops,
            reject_crops=reject_crops,
            first_stage_only=first_stage_only,
            branches_only=branches_only,
        )
    out = {k: v.float() for k, v in out.items()}

    # eq. 4.6-4.7: targets follow the predicted canonical origin (the prediction itself is not trained by them)
    T_canon_noise = out["T_canon_obj"]
    T_cam_canon_true = T_cam_obj @ invert_transform(T_canon_noise.detach() @ T_noise_obj)  # (B, N, 4, 4)
    zero = (out["R_crop_canon"] if branches_only else out["zmap"]).sum() * 0
    terms = (
        {"seg": zero, "z": zero, "heat": zero}
        if branches_only
        else _first_stage_terms(out, batch, T_cam_canon_true, index, present, N)
    )
    terms["offset"] = terms["centre"] = terms["category"] = terms["translation"] = (
        zero  # the foreground's and the crop branch's
    )
    if "offsets" in out:  # L1 on the offsets to the centre of each object's visible pixels
        instance = resize_labels(
            batch["instance_mask"].long(), batch["image"].shape[-2] // 2
        )  # the segmentation's size
        offsets, on_object = centroid_offsets(instance)
        if bool(on_object.any()):
            terms["offset"] = (out["offsets"] - offsets).abs().sum(1)[on_object].mean()
        if "centre_logits" in out:  # the centres themselves, as the origin heatmap's peaks are learned
            terms["centre"] = focal_loss(out["centre_logits"], centre_targets(instance))
    if first_stage_only or not bool(present.any()):
        terms.update(scene=zero, canonical=zero, reg=zero)
    else:
        symmetric = gather_slots(batch["symmetric"], index)
        T_cam_noise_true = T_cam_obj @ invert_transform(T_noise_obj)
        T_cam_canon_pred = make_transform(out["R_cam_canon"], translation_of(T_cam_canon_true))
        T_cam_noise_pred = T_cam_canon_pred @ T_canon_noise
        sel = present
        if config.rotation_loss == "diameter":  # in the crop camera, on the points in the canonical frame
            k = config.crop_repeats
            each = lambda x: x.repeat_interleave(k, 1)  # noqa: E731  (B, N, ...) -> (B, N * k, ...), slot-major
            R_crop_canon_true = out["R_crop_cam"] @ each(rotation_of(T_cam_canon_true))  # (B, N * k, 3, 3)
            canon_points = each(apply_transform(T_canon_noise, noisy))  # (B, N * k, P, 3)
            diameter, axis = gather_slots(batch["diameter"], index), gather_slots(batch["symmetry_axis"], index)
            axis = (rotation_of(T_canon_noise.detach() @ T_noise_obj) @ axis[..., None])[..., 0]  # the canonical frame
            s = each(sel)
            hypotheses = {"R": out["R_crop_canon"][s], "score": out["score"][s]}
            if "category_logits" in out:  # the crop names its slot's category
                slot = torch.arange(N, device=device).repeat_interleave(k).expand(s.shape)
                logits, labels = out["category_logits"][s], slot[s]
                if "reject_logits" in out:  # and the candidates that are no object say so (class N)
                    logits = torch.cat((logits, out["reject_logits"]))
                    labels = torch.cat((labels, labels.new_full(out["reject_logits"].shape[:1], N)))
                terms["category"] = F.cross_entropy(logits, labels)
            terms["scene"] = branch_loss(
                net.crop_branch,
                hypotheses,
                R_crop_canon_true[s],
                canon_points[s],
                each(diameter)[s],
                each(symmetric)[s],
                each(axis)[s],
            )
            if "t_code" in out:  # L1 on (du, dv, log rho) of the canonical origin in each crop
                extent = each(object_extent(noisy))
                code_true = encode_translation(
                    each(translation_of(T_cam_canon_true)),
                    out["R_crop_cam"],
                    out["K_crop"],
                    extent,
                    net.config.crop.crop_size,
                )
                # an object almost wholly outside the image can have its origin beside or behind the crop's camera
                # (no finite log-depth): such crops teach no translation
                usable = s & torch.isfinite(code_true).all(-1) & (code_true[..., :2].abs() <= 1).all(-1)
                if bool(usable.any()):
                    terms["translation"] = (out["t_code"][usable] - code_true[usable]).abs().sum(-1).mean()
        else:
            terms["scene"] = scene_loss(T_cam_noise_pred[sel], T_cam_noise_true[sel], noisy[sel], symmetric[sel]).mean()
        canon_points = _subsample(noisy, config.canonical_points, generator)
        categories = torch.arange(1, N + 1, device=device).expand_as(present)
        if branches_only:  # the canonical module runs without gradients: nothing to train
            terms["canonical"] = terms["reg"] = zero
        else:
            terms["canonical"] = canonical_loss(canon_points[sel], T_canon_noise[sel], categories[sel])
            terms["reg"] = origin_surface_penalty(
                apply_transform(T_canon_noise[sel], canon_points[sel]), config.reg_threshold
            ).mean()
    metric = terms["z"] + config.beta * terms["canonical"] + config.gamma * terms["reg"]  # m^2
    rotation = config.alpha * terms["scene"] + terms["translation"]
    if config.rotation_loss == "scene":
        metric, rotation = metric + rotation, 0.0  # SceneLoss is in m^2 too
    loss = (
        terms["seg"]
        + config.offset_weight * terms["offset"]
        + terms["centre"]
        + terms["category"]
        + terms["heat"]
        + rotation
        + config.metric_loss_scale * metric
    )
    return StepResult(loss, {**{k: float(v.detach()) for k, v in terms.items()}, "total": float(loss.detach())})


def _first_stage_terms(
    out: dict[str, Tensor], batch: dict[str, Tensor], T_cam_canon_true: Tensor, index: Tensor, present: Tensor, N: int
) -> dict[str, Tensor]:
    """The segmentation, z-map and heatmap losses; the heatmap and z-map targets follow each slot's canonical origin
    in ``T_cam_canon_true`` (B, N, 4, 4) (eq. 4.6-4.7)."""
    origins = translation_of(batch["T_cam_obj"]).clone()  # (B, M, 3): other objects keep their own origin
    b, n = present.nonzero(as_tuple=True)
    origins[b, index[b, n]] = translation_of(T_cam_canon_true)[b, n]
    H, W = batch["image"].shape[-2:]  # the heads' output sizes follow the image (256 -> 128 / 64 / 32)
    sizes = TargetSizes(seg=H // 2, zmap=H // 4, heatmap=H // 8)
    targets = dense_targets(
        batch["instance_mask"].long(), batch["category"], origins, batch["K"], num_categories=N, sizes=sizes
    )
    return {
        "seg": F.cross_entropy(
            out["seg_logits"], targets["seg"].clamp_max(out["seg_logits"].shape[1] - 1)
        ),  # foreground: 0 / 1
        "z": (((out["zmap"] - targets["zmap"]) ** 2) * targets["zmask"]).sum() / targets["zmask"].sum().clamp_min(1),
        "heat": focal_loss(out["heatmap_logits"], targets["heatmap"]),
    }


def _annotation_masks(batch: dict[str, Tensor], size: int) -> Tensor:
    """The visible mask of every annotated object of the batch at ``size`` x ``size``: (B, M, size, size) bool
    (empty for padding)."""
    labels = resize_labels(batch["instance_mask"].long(), size)  # (B, size, size), -1 none
    return labels[:, None] == torch.arange(batch["category"].shape[1], device=labels.device)[None, :, None, None]


def _first_stage_outputs(net: CaRET, images: Tensor, config: TrainConfig) -> dict[str, Tensor]:
    """The first stage's outputs without gradients, in float32 (where a step reads the model's own objects)."""
    with torch.no_grad(), autocast(images.device, config.precision):
        return {k: v.float() for k, v in net.first_stage(images)[1].items()}


def _step_images(batch: dict[str, Tensor], config: TrainConfig, generator: torch.Generator) -> Tensor:
    """The batch's images as a step feeds them to the network: (B, 3, H, W), with the camera noise and memory
    layout of ``config``."""
    images = batch["image"]
    if config.camera_noise:
        images = camera_noise(images.cpu(), generator=generator).to(images.device)
    return images.contiguous(memory_format=torch.channels_last) if config.channels_last else images


def naming_step(model: CaRET, batch: dict[str, Tensor], config: TrainConfig, generator: torch.Generator) -> StepResult:
    """The loss of one batch in the naming epochs (``config.naming_epochs``): the namer's cross-entropy on the
    candidates that the (frozen) first stage finds in the frames, each labelled with the category of the
    annotated object it stands for or "no object" (:func:`caret.instances.candidate_labels`), cut as
    ``config.crop_repeats`` crops each with the training augmentation (jittered boxes, rolls). Only the namer
    gets gradients; the terms other than ``category`` are 0.

    Args:
        model: a :class:`caret.models.CaRET` (or its DistributedDataParallel wrapper) whose crop branch has a
            started namer. batch, config, generator: as for :func:`training_step`.
    """
    net = model.module if isinstance(model, DistributedDataParallel) else model
    N, device = net.config.num_categories, batch["image"].device
    images = _step_images(batch, config, generator)
    first = _first_stage_outputs(net, images, config)
    candidates, valid = net.candidates(first, N)  # (B, N + 2, H/2, W/2)
    labels = candidate_labels(
        candidates, valid, _annotation_masks(batch, candidates.shape[-1]), batch["category"], N
    )  # (B, N + 2)
    namer = net.crop_branch.namer
    if not bool(
        valid.any()
    ):  # nothing found in these frames: no gradient (weight decay and momentum still move the namer)
        loss = sum(p.sum() for p in namer.parameters()) * 0.0
    else:
        k = config.crop_repeats
        chosen = valid.repeat_interleave(k, 1)  # (B, (N + 2) * k), candidate-major as the crops
        crops = crop_inputs(images.float(), candidates, batch["K"], net.config.crop, generator, repeats=k)[0][
            chosen
        ]  # (C, 4, S, S)
        if config.channels_last:
            crops = crops.contiguous(memory_format=torch.channels_last)
        with autocast(device, config.precision):
            logits = namer(crops).float()  # (C, N + 1)
        loss = F.cross_entropy(logits, labels.repeat_interleave(k, 1)[chosen])
    terms = {k: 0.0 for k in LOSS_TERMS}
    terms["category"] = terms["total"] = float(loss.detach())
    return StepResult(loss, terms)
