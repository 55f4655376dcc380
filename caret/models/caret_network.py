"""CaRET (thesis chapter 4): the first stage, the canonical module and the per-category pose branches; the baseline; the crops the branches read."""

from __future__ import annotations

import math
from dataclasses import replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from caret.crop_rotation import CropRotationConfig, CropRotationNet, CropTranslationNet, make_crops
from caret.crops import crop_to_camera, decode_translation, object_extent, paste_crop_maps
from caret.decode import blend_depth, boxes_from_masks, category_masks, mean_depth, scale_boxes
from caret.instances import (
    assign_slots,
    assignment_score,
    centre_peaks,
    centre_votes,
    foreground_mask,
    group_instances,
    heatmap_scores,
    split_alternatives,
)
from caret.losses import FOCAL_PRIOR_BIAS
from caret.models.config import SPLIT_MIN_PART, SPLIT_MIN_SEPARATION, CaretConfig
from caret.models.parts import (
    CanonicalModule,
    FineHead,
    PointNet,
    RefineNetBackbone,
    RotationBranch,
    normalised_boxes,
    roi_align,
)
from caret.rotations import rotation_medoid
from caret.runtime import evaluating

# ---------------------------------------------------------------------------------------------
# The models
# ---------------------------------------------------------------------------------------------


class CaRET(nn.Module):
    """The full pipeline: ``images (B, 3, H, W)``, ``points (B, N, P, 3)`` (one object per category slot) ->
    outputs for the losses and :func:`caret.decode.decode`.

    Outputs: ``seg_logits`` (B, N + 1, H/2, W/2) (2 classes with ``segmentation == "foreground"``, which adds
    ``offsets`` (B, 2, H/2, W/2)); ``zmap`` (B, N, H/4, W/4); ``heatmap_logits`` (B, N, H/8, W/8); ``signature``
    (B, N, F); ``T_canon_obj`` (B, N, 4, 4) (the identity for the baseline); ``rois`` (B, N, 4) the boxes used,
    as edge fractions; ``R_cam_canon`` (B, N, 3, 3); ``masks`` (B, N, H/2, W/2) each slot's object where the crop
    branch found them itself.
    """

    def __init__(self, config: CaretConfig = CaretConfig()):
        super().__init__()
        self.config = config
        n, c = config.num_categories, config.refine_channels
        self.backbone = RefineNetBackbone(config.width, c)
        classes = 2 if config.segmentation == "foreground" else n + 1
        self.seg_head = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(c, classes, 1))
        self.offset_head = None
        if config.segmentation == "foreground":  # per pixel, (du, dv) to its object's centre
            self.offset_head = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(c, 2, 1))
        self.centre_head = None
        if config.centre_head:  # per pixel, the logit of an object's visible centroid being there
            self.centre_head = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(c, 1, 1))
            nn.init.constant_(self.centre_head[-1].bias, FOCAL_PRIOR_BIAS)
        self.fine_head = FineHead(c, config.width) if config.fine_head else None
        self.z_head = nn.Sequential(nn.Conv2d(c, c, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(c, n, 1))
        self.heat_head = nn.Sequential(
            nn.Conv2d(c, c, 3, stride=2, padding=1), nn.ReLU(inplace=True), nn.Conv2d(c, n, 1)
        )
        nn.init.constant_(self.z_head[-1].bias, config.initial_depth)
        nn.init.constant_(self.heat_head[-1].bias, FOCAL_PRIOR_BIAS)
        self.pointnet = PointNet(config.point_features)
        self.canonical = CanonicalModule(config) if config.canonical else None
        if config.rotation_input == "crop":
            crop = replace(
                config.crop,
                num_categories=n,
                signature_features=config.point_features if config.crop_signature else 0,
                classify=config.segmentation == "foreground",
            )
            self.crop_branch = CropRotationNet(crop)
            self.crop_translation = (
                CropTranslationNet(replace(crop, width=config.translation_width))
                if config.translation_input == "crop"
                else None
            )
            self.branches = nn.ModuleList()
        else:
            self.crop_branch = self.crop_translation = None
            self.branches = nn.ModuleList(RotationBranch(config, c) for _ in range(n))

    def first_stage(self, images: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Backbone features (B, C, H/4, W/4) and the segmentation, z-map and heatmap outputs (and ``offsets``
        (B, 2, H/2, W/2) with ``segmentation == "foreground"``, ``centre_logits`` (B, 1, H/2, W/2) with
        ``centre_head``; with ``fine_head`` the foreground's logits and offsets carry its correction)."""
        features, stem = self.backbone.features(images)
        up = lambda x: F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)  # noqa: E731
        out = {
            "seg_logits": up(self.seg_head(features)),
            "zmap": self.z_head(features),
            "heatmap_logits": self.heat_head(features),
        }
        if self.offset_head is not None:
            out["offsets"] = up(self.offset_head(features))
        if self.fine_head is not None:  # corrections at H/2 from the stem's detail
            correction = self.fine_head(features, stem)
            if (
                correction.shape[-2:] != out["offsets"].shape[-2:]
            ):  # H not a multiple of 4: the stem's grid is not twice H/4's
                correction = F.interpolate(
                    correction, size=out["offsets"].shape[-2:], mode="bilinear", align_corners=False
                )
            out["seg_logits"] = out["seg_logits"] + correction[:, :2]
            out["offsets"] = out["offsets"] + correction[:, 2:]
        if self.centre_head is not None:
            out["centre_logits"] = up(self.centre_head(features))
        return features, out

    def candidates(self, out: dict[str, Tensor], slots: int) -> tuple[Tensor, Tensor]:
        """The objects a foreground model finds: its foreground (opened by ``foreground_opening``) split by the
        centre votes into at most ``slots + 2`` candidates (:func:`caret.instances.group_instances`; with
        ``centre_head``, around the centre heatmap's peaks), ``masks`` (B, slots + 2, H/2, W/2) bool and ``valid``
        (B, slots + 2) bool, from the first stage's outputs ``out``."""
        foreground = foreground_mask(out["seg_logits"].detach(), self.config.foreground_opening)
        centres = centre_peaks(out["centre_logits"].detach(), slots + 2) if "centre_logits" in out else None
        return group_instances(foreground, out["offsets"].detach(), slots + 2, centres=centres)

    def object_masks(self, images: Tensor, out: dict[str, Tensor], K: Tensor, slots: int) -> Tensor:
        """Each category slot's mask from the first stage's outputs, (B, N, H/2, W/2) bool (empty: not found).

        ``"category"``: the category's pixels (:func:`caret.decode.category_masks`). ``"foreground"``: the
        foreground split into objects by their centre votes (:func:`caret.instances.group_instances`, up to
        ``N + 2`` candidates), each candidate's crop classified, and each slot given its most likely candidate
        (:func:`caret.instances.assign_slots`; with ``heat_naming``, the heatmap's vote added). With ``split_merged``,
        an image with fewer candidates than slots has its candidates split (:func:`caret.instances.split_alternatives`)
        and named again, keeping the split whose names score highest, one round per missing candidate.
        """
        if self.config.segmentation == "category":
            return category_masks(out["seg_logits"].detach())
        candidates, valid = self.candidates(out, slots)
        heat = out["heatmap_logits"].detach()
        index, found, _ = self._name_candidates(images, heat, K, candidates, valid, slots)
        if self.config.split_merged:
            candidates, index, found = self._split_short_images(
                images, heat, K, out["offsets"].detach(), candidates, valid, index, found
            )
        masks = candidates.gather(1, index[..., None, None].expand(-1, -1, *candidates.shape[-2:]))
        return masks & found[..., None, None]

    def refined_masks(self, images: Tensor, masks: Tensor, K: Tensor, signature: Tensor) -> Tensor:
        """``refine_masks``: each slot's mask (B, N, h, w) bool taken again from the crop translation's mask head.

        The slot's ``test_rolls`` crops are cut at ``masks`` as the branches' would be; the head's probabilities are
        read back at the mask's pixels (:func:`caret.crops.paste_crop_maps`) and averaged over the looks that see each
        pixel; the new mask is where that exceeds one half, each pixel going to the slot most likely to hold it (so
        the new masks are disjoint, as visible masks are, but for exact ties). Empty slots, and slots whose new mask
        is empty, keep ``masks`` (which may then overlap another slot's new one). ``signature`` (B, N, F) is the
        slots' PointNet signature.
        """
        B, N, h, w = masks.shape
        k = self.config.test_rolls
        patches, R_crop_cam, K_crop = crop_inputs(images, masks, K, self.config.crop, repeats=k)  # (B, N * k, ...)
        category = torch.arange(N, device=images.device).repeat_interleave(k).expand(B, N * k)
        _, logits = self.crop_translation.code_and_mask(
            patches.flatten(0, 1), category.flatten(), signature.repeat_interleave(k, 1).flatten(0, 1)
        )
        with torch.autocast(images.device.type, enabled=False):
            probability, inside = paste_crop_maps(torch.sigmoid(logits.float()), R_crop_cam.flatten(0, 1).float(), K_crop.flatten(0, 1).float(),
                                                  K.float().repeat_interleave(N * k, 0), self.config.crop.crop_size, images.shape[-2:], (h, w))  # fmt: skip
        found = masks.flatten(2).any(-1)  # (B, N); an empty slot's crop is the whole image: it claims nothing
        looks = inside.unflatten(0, (B, N, k)).sum(2)  # (B, N, h, w)
        probability = probability.unflatten(0, (B, N, k)).sum(2) / looks.clamp_min(1) * found[..., None, None]
        refined = (probability > 0.5) & (
            probability >= probability.amax(1, keepdim=True)
        )  # a pixel to its likeliest slot
        keep = found & refined.flatten(2).any(-1)
        return torch.where(keep[..., None, None], refined, masks)

    def _split_short_images(
        self,
        images: Tensor,
        heat: Tensor,
        K: Tensor,
        offsets: Tensor,
        candidates: Tensor,
        valid: Tensor,
        index: Tensor,
        found: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """``split_merged``: in the images with fewer ``valid`` candidates (B, M) than slots, one candidate more per
        round, the split (:func:`caret.instances.split_alternatives`) whose names score highest; returns new
        ``candidates`` (B, M, H/2, W/2), ``index`` and ``found`` (B, N) (the arguments are left as they were)."""
        slots = index.shape[1]
        candidates, valid, index, found = candidates.clone(), valid.clone(), index.clone(), found.clone()
        votes = centre_votes(offsets)
        for _ in range(slots):
            alternatives, alternative_valid, image = split_alternatives(
                candidates, valid, votes, valid.sum(1) < slots, SPLIT_MIN_PART, SPLIT_MIN_SEPARATION
            )
            if len(image) == 0:
                break
            a_index, a_found, a_score = self._name_candidates(
                images[image], heat[image], K[image], alternatives, alternative_valid, slots
            )
            for b in image.unique().tolist():
                own = (image == b).nonzero()[:, 0]  # image b's alternatives
                a = int(own[a_score[own].argmax()])
                candidates[b], valid[b], index[b], found[b] = (
                    alternatives[a],
                    alternative_valid[a],
                    a_index[a],
                    a_found[a],
                )
        return candidates, index, found

    def _name_candidates(
        self, images: Tensor, heat: Tensor, K: Tensor, candidates: Tensor, valid: Tensor, slots: int
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Each slot's candidate (:func:`caret.instances.assign_slots` over the crop classifier's names of the
        candidates (B, M, H/2, W/2), with ``heat_naming`` the heatmap ``heat``'s vote added): ``index``, ``found``
        (B, N) and the assignment's summed log-probability ``score`` (B,)."""
        patches = crop_inputs(images, candidates, K, self.config.crop)[0]  # (B, M, C, S, S)
        with evaluating(self.crop_branch):  # as at test time, also inside a training step (crop_masks="predicted")
            logits = self.crop_branch.classify(patches.flatten(0, 1)).unflatten(0, patches.shape[:2])  # (B, M, N [+ 1])
        extra = self.config.heat_naming * heatmap_scores(heat, candidates) if self.config.heat_naming else None
        index, found = assign_slots(logits, valid, slots, extra)
        return index, found, assignment_score(logits, index, found, extra)

    def forward(
        self,
        images: Tensor,
        points: Tensor,
        rois: Tensor | None = None,
        *,
        K: Tensor | None = None,
        crops: tuple[Tensor, Tensor, Tensor] | None = None,
        reject_crops: Tensor | None = None,
        first_stage_only: bool = False,
        branches_only: bool = False,
        masks: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """Run both stages (or one alone).

        Args:
            images: (B, 3, H, W) float in [0, 1].
            points: (B, N, P, 3) each category slot's surface points in its object frame (after any noise).
            rois: optional (B, N, 4) boxes as edge fractions (e.g. from ground-truth masks during staged
                training); by default they come from the predicted segmentation.
            K: (B, 3, 3) intrinsics; needed by the crop branch when ``crops`` is not given.
            crops: crop branch only: ``(crops (B, N * k, C, S, S), R_crop_cam, K_crop (B, N * k, 3, 3))`` made
                by the caller, ``k`` crops per category slot (training: ground-truth masks, jittered boxes and rolls,
                :func:`crop_inputs`); by default ``test_rolls`` per slot, cut at the boxes of the predicted
                segmentation and rolled evenly. In eval mode a slot's k crops are read together (the medoid of their
                rotations, the mean of their translations), in training mode from the first.
            reject_crops: crop branch with ``crop.reject`` only: (R, C, S, S) crops of candidates that are no
                object, to be classified (training).
            first_stage_only: return the first stage's outputs, ``signature`` and ``T_canon_obj`` alone (staged
                training; the latter two without gradients): the rotation and translation branches do not run,
                so their BatchNorm statistics stay as they are.
            branches_only: crop branch only: run the crop branches alone on the given ``crops`` (training them
                without the first stage); the first stage does not run and its outputs are left out, and the
                signature and ``T_canon_obj`` come without gradients.
            masks: (B, N, h, w) bool, the objects the given ``crops`` were cut at, for ``config.zmap_depth`` (the
                crops cut here bring their own; given crops without masks read the crop's depth alone, as in
                training).

        Returns:
            The dict described in the class docstring; the crop branch adds ``R_crop_canon`` (B, N * k, H, 3, 3)
            (its hypotheses for every crop), ``score`` (B, N * k, H), ``R_crop_cam`` and ``K_crop`` (B, N * k, 3, 3);
            ``R_cam_canon`` is read from the first crop of each slot (in eval mode: the medoid of its k crops). With
            ``translation_input == "crop"`` also ``t_code`` (B, N * k, 3) and ``t_cam_canon`` (B, N, 3) from the first
            crop of each slot (in eval mode: the mean of its k crops, its depth blended with the z-map's where
            ``config.zmap_depth`` and the masks say so). With ``branches_only`` the first stage's outputs are absent. With
            ``reject_crops`` also ``reject_logits`` (R, N + 1).
        """
        if branches_only and (crops is None or self.crop_branch is None or masks is not None):
            raise ValueError(
                "branches_only trains the crop branches on the crops it is given: pass crops (rotation_input='crop'), no masks"
            )
        if masks is not None and crops is None:
            raise ValueError(
                "masks name the objects the given crops were cut at: pass them with crops (without crops the model cuts its own)"
            )
        features, out = (None, {}) if branches_only else self.first_stage(images)
        # staged training reads the canonical frame (for the targets) without training it: no graph to keep
        with torch.set_grad_enabled(torch.is_grad_enabled() and not (first_stage_only or branches_only)):
            signature = self.pointnet(points)  # (B, N, F)
            B, N = signature.shape[:2]
            if self.canonical is not None:
                T_canon_obj = self.canonical(signature)
            else:
                T_canon_obj = torch.eye(4, device=images.device, dtype=signature.dtype).expand(B, N, 4, 4)
        if first_stage_only:
            return {**out, "signature": signature, "T_canon_obj": T_canon_obj}
        if self.crop_branch is not None:
            if crops is None:
                if K is None:
                    raise ValueError("CaRET with rotation_input='crop' needs K (or crops) in forward")
                out["masks"] = self.object_masks(images, out, K, N)
                if self.config.refine_masks:
                    out["masks"] = self.refined_masks(images, out["masks"], K, signature)
                crops = crop_inputs(
                    images, out["masks"], K, self.config.crop, repeats=self.config.test_rolls
                )  # rolled evenly
            patches, R_crop_cam, K_crop = crops  # (B, N * k, ...): k crops of each category slot, slot-major
            k = patches.shape[1] // N
            rolled = k > 1 and not (
                self.training or branches_only
            )  # at test time a slot's k looks are read together; in training its first
            category = torch.arange(N, device=images.device).repeat_interleave(k).expand(B, N * k)
            flat = (
                patches.flatten(0, 1),
                category.flatten(),
                signature.repeat_interleave(k, 1).flatten(0, 1),
            )  # (B * N * k, ...)
            rotation = self.crop_branch(*flat, reject_crops=reject_crops)
            best = CropRotationNet.best(rotation).unflatten(0, (B, N * k))  # (B, N * k, 3, 3)
            R = crop_to_camera(best, R_crop_cam)  # (B, N * k, 3, 3) R_cam_canon from each crop
            R = (
                rotation_medoid(R.unflatten(1, (N, k)).float()) if rolled else R[:, ::k]
            )  # (B, N, 3, 3): the looks' medoid, or the first
            extra = {"R_crop_canon": rotation["R"].unflatten(0, (B, N * k)), "score": rotation["score"].unflatten(0, (B, N * k)),
                     "R_crop_cam": R_crop_cam, "K_crop": K_crop}  # fmt: skip
            if "category_logits" in rotation:
                extra["category_logits"] = rotation["category_logits"].unflatten(0, (B, N * k))
            if "reject_logits" in rotation:
                extra["reject_logits"] = rotation["reject_logits"]
            if self.crop_translation is not None:
                code = self.crop_translation(*flat).unflatten(0, (B, N * k))  # (B, N * k, 3)
                extent = object_extent(points.float())  # (B, N)
                extra["t_code"] = code
                with torch.autocast(images.device.type, enabled=False):  # metres: float32, not bf16
                    t = decode_translation(
                        code.float(),
                        R_crop_cam.float(),
                        K_crop.float(),
                        extent.repeat_interleave(k, 1),
                        self.config.crop.crop_size,
                    )  # (B, N * k, 3)
                    t = (
                        t.unflatten(1, (N, k)).mean(2) if rolled else t[:, ::k]
                    )  # (B, N, 3) the looks' mean, or the first
                    masks = out.get("masks") if masks is None else masks
                    if masks is not None and any(
                        self.config.zmap_weights
                    ):  # the z-map over each object's mask (eq. 4.7) too
                        weight = torch.tensor(
                            self.config.zmap_weights, device=t.device
                        )  # (N,), broadcast over the batch
                        t = blend_depth(t, mean_depth(out["zmap"].float(), masks), weight)
                    extra["t_cam_canon"] = t
            if rois is None:
                rois = torch.zeros(B, N, 4, device=images.device)  # unused by the crop branch
        else:
            if rois is None:
                masks = category_masks(out["seg_logits"].detach())
                boxes, _ = boxes_from_masks(masks)
                rois = normalised_boxes(boxes, masks.shape[-1], masks.shape[-2])
            patches = roi_align(features, rois, self.config.roi_size)  # (B, N, C, S, S)
            R = torch.stack([branch(patches[:, k], signature[:, k]) for k, branch in enumerate(self.branches)], 1)
            extra = {}
        return {**out, "signature": signature, "T_canon_obj": T_canon_obj, "rois": rois, "R_cam_canon": R, **extra}


def crop_inputs(
    images: Tensor,
    masks: Tensor,
    K: Tensor,
    config: CropRotationConfig,
    generator: torch.Generator | None = None,
    repeats: int = 1,
    boxes: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """The crop branch's inputs from per-category masks: ``repeats`` crops per (image, category).

    Args:
        images: (B, 3, H, W) float in [0, 1].
        masks: (B, N, h, w) bool per-category masks at any resolution that divides the image's (the predicted
            segmentation at H/2, or ground truth at H); at most one object per category.
        K: (B, 3, 3).
        config: crop settings. generator: augmentation (jittered boxes, roll) when given.
        repeats: k, crops of each object (each with its own augmentation): more rotation samples per frame.
            Without a generator the k crops of an object are rolled by ``360 j / k`` degrees, j = 0..k-1 (for
            test-time augmentation: ``CaretConfig.test_rolls``).
        boxes: (B, N, 4) inclusive ``[x0, y0, x1, y1]`` image-pixel boxes to cut at instead of the masks' (e.g.
            the boxes of a first pose's projected mesh, docs/training.md row N4); the masks still give the mask
            channel. ``None``: the masks' boxes.

    Returns:
        ``crops`` (B, N * k, C, S, S), ``R_crop_cam`` and ``K_crop`` (B, N * k, 3, 3), slot-major (the k crops
        of slot 0 first). An empty mask gives a crop of the whole image.
    """
    B, N, h, w = masks.shape
    H, W = images.shape[-2:]
    if boxes is None:
        boxes = scale_boxes(boxes_from_masks(masks)[0], W / w)  # (B, N, 4) image pixels
    labels = (masks * torch.arange(1, N + 1, device=masks.device)[:, None, None]).amax(1)  # (B, h, w) 0 = none
    if (h, w) != (H, W):
        labels = F.interpolate(labels[:, None].float(), size=(H, W), mode="nearest")[:, 0].long()
    k = repeats
    frame = torch.arange(B, device=images.device).repeat_interleave(N * k)
    gt = torch.arange(1, N + 1, device=images.device).repeat_interleave(k).repeat(B)
    boxes = boxes.repeat_interleave(k, 1).flatten(0, 1)
    theta = None
    if generator is None and k > 1:
        theta = (torch.arange(k, device=images.device, dtype=K.dtype) * (2 * math.pi / k)).repeat(B * N)
    patches, R_crop_cam, K_crop = make_crops(
        images.permute(0, 2, 3, 1), labels, frame, gt, boxes, K.repeat_interleave(N * k, 0), config, generator, theta
    )
    return patches.unflatten(0, (B, N * k)), R_crop_cam.unflatten(0, (B, N * k)), K_crop.unflatten(0, (B, N * k))


def baseline(config: CaretConfig = CaretConfig()) -> CaRET:
    """CaRET without the canonical module (the thesis's baseline)."""
    return CaRET(replace(config, canonical=False))


def parameter_count(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
