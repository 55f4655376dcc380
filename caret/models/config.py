"""The network's settings: :class:`CaretConfig` (the thesis's values, and every departure from them named)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from caret.crop_rotation import CropRotationConfig
from caret.rotations import get_representation

SPLIT_MIN_PART = 24
"""``CaretConfig.split_merged``: the fewest pixels (H/2; 96 of the image) in each part of a split candidate, about the
smallest object a candidate stands for."""

SPLIT_MIN_SEPARATION = 2.5
"""``CaretConfig.split_merged``: the least distance (pixels at H/2) between the mean votes of a split's two parts. On
val_known the 5 of 39 splits under it parted one object, none two (docs/training.md, row R6)."""


@dataclass(frozen=True)
class CaretConfig:
    """Sizes of a CaRET / CaRE model.

    Attributes:
        num_categories: N, categories with their own heads and branches.
        rotation: ``"quat"``, ``"6d"`` or ``"9d"`` for both ``T_canon_obj`` and ``R_cam_canon``.
        width: channels of the encoder's first stage (stages: w, 2w, 4w, 8w).
        refine_channels: channels of the refinement path and the heads.
        roi_size: side of the RoI-aligned feature patch (the thesis: 128).
        branch_channels: channels of the rotation branches' convolutions.
        point_features: size of the PointNet signature.
        hidden: width of the MLPs.
        canonical: learn ``T_canon_obj``; ``False`` is the baseline.
        initial_depth: the z-map head's initial output, metres (about the cameras' distance).
        rotation_input: ``"roi"`` (the thesis): the rotation branches read RoI-aligned backbone features;
            ``"crop"``: one crop rotation branch (:mod:`caret.crop_rotation`) reads a perspective zoom-in crop
            of the image around each object's box, masked by its segmentation, and predicts the allocentric
            rotation (docs/training.md, the rotation ladder).
        crop: the crop branch's sizes (used when ``rotation_input == "crop"``).
        translation_input: ``"heatmap"`` (the thesis): the canonical origin from the heatmap's peak and the
            z-map; ``"crop"``: from the crop branch, as an offset in the crop and a depth relative to the crop's
            scale and the object's size (:func:`caret.crops.encode_translation`; needs ``rotation_input ==
            "crop"``), by its own small crop network (``translation_width`` channels in its first stage). The
            heatmap and z-map are still trained and output.
        crop_signature: the crop branch's head also reads the PointNet signature, as the thesis's rotation MLP
            does (``False``: the crop alone; docs/training.md, probe rows K).
        segmentation: ``"category"`` (the thesis): an ``(N + 1)``-class segmentation, one mask per category;
            ``"foreground"``: a two-class foreground and per-pixel offsets to the object's centre, split into
            objects by their votes, each named by the crop branch's classifier (:mod:`caret.instances`; needs
            ``rotation_input == "crop"``; docs/training.md, rows S).
        heat_naming: ``segmentation == "foreground"`` only: the weight of the first stage's per-category origin
            heatmap beside the crop classifier when the candidates are named, ``log p(n | crop of m) + heat_naming *
            heatmap_scores[m, n]`` (:func:`caret.instances.heatmap_scores`); 0: the classifier alone
            (docs/training.md, row F5).
        test_rolls: crop branch only: at test time each object's crop is seen turned by ``360 j / test_rolls``
            degrees about its optical axis, j = 0..test_rolls-1; the rotation is the medoid of their estimates
            (:func:`caret.rotations.rotation_medoid`) and the translation their mean (1: one crop, docs/training.md,
            row F7).
        foreground_opening: ``segmentation == "foreground"`` only: the side (odd, pixels of the mask's resolution)
            of the square morphological opening that cleans the predicted foreground before it is split into
            candidates (:func:`caret.instances.foreground_mask`; 1 to 15, 1: none; docs/training.md, row F8).
        zmap_depth: ``translation_input == "crop"`` only: the weight ``w`` of the first stage's z-map in the
            canonical origin's depth, ``log z = (1 - w) log z_crop + w log z_map`` along the crop translation's ray,
            with ``z_map`` the z-map averaged over the object's mask (the thesis's decoding,
            :func:`caret.decode.mean_depth`): the z-map does not rest on the mask's box, whose errors the crop's
            depth follows (0: the crop's alone; 0 to 1; docs/training.md, row B3). A tuple gives one weight per
            category slot, in class-id order (``num_categories`` of them; docs/training.md, row Q3).
        centre_head: ``segmentation == "foreground"`` only: the first stage also predicts a class-agnostic centre
            heatmap (``centre_logits``, trained towards Gaussians at the objects' visible centroids,
            :func:`caret.instances.centre_targets`), and the candidates' centres are its peaks
            (:func:`caret.instances.centre_peaks`) instead of the densest cells of the offsets' votes
            (Panoptic-DeepLab's centres; docs/training.md, row M1). The thesis has neither.
        fine_head: ``segmentation == "foreground"`` only: the foreground's logits and centre offsets are refined at
            H/2 (:class:`FineHead`): a head reads the backbone's features (H/4, upsampled) beside the encoder's stem
            (H/2) and adds a correction to both upsampled outputs, so that the offsets can change sharply between
            two touching objects. Its last layer starts at zero: a trained model given the head reads as before
            (docs/training.md, row R3). The thesis has no candidates.
        split_merged: ``segmentation == "foreground"`` only: an image with fewer candidates than category slots (each
            image holds one object per category; two touching objects' votes fused into one centre) has one of its
            candidates split in two by 2-means over the pixels' centre votes (:func:`caret.instances.split_in_two`),
            each candidate in turn, and keeps the split whose naming scores highest, until the slots are filled or no
            candidate splits into parts of :data:`SPLIT_MIN_PART` pixels whose votes lie :data:`SPLIT_MIN_SEPARATION`
            apart (docs/training.md, row R6). Inference only.
        refine_masks: with ``crop.mask_head``: each object's mask is taken again from the crop translation's mask
            head, read on the crops cut at the mask found first (its ``test_rolls`` looks averaged where they see a
            pixel; more than half likely, each pixel to one slot), and the crops are cut again at it before the
            branches read them and the z-map is averaged over it (:meth:`CaRET.refined_masks`; docs/training.md, row
            R10). A slot the head sees nothing of keeps its first mask. Inference only.
    """

    num_categories: int = 4
    rotation: str = "6d"
    width: int = 32
    refine_channels: int = 64
    roi_size: int = 16
    branch_channels: int = 64
    point_features: int = 256
    hidden: int = 256
    canonical: bool = True
    initial_depth: float = 0.7
    rotation_input: str = "roi"
    crop: CropRotationConfig = CropRotationConfig()
    translation_input: str = "heatmap"
    translation_width: int = 16
    crop_signature: bool = True
    segmentation: str = "category"
    heat_naming: float = 0.0
    test_rolls: int = 1
    foreground_opening: int = 3
    zmap_depth: float | tuple[float, ...] = 0.0
    centre_head: bool = False
    fine_head: bool = False
    split_merged: bool = False
    refine_masks: bool = False

    @property
    def zmap_weights(self) -> tuple[float, ...]:
        """``zmap_depth`` as one weight per category slot (a single weight repeated)."""
        return self.zmap_depth if isinstance(self.zmap_depth, tuple) else (self.zmap_depth,) * self.num_categories

    def __post_init__(self):
        get_representation(self.rotation)  # raises with the valid names
        if isinstance(self.crop, dict):  # read back from JSON
            object.__setattr__(self, "crop", CropRotationConfig(**self.crop))
        if self.rotation_input not in ("roi", "crop"):
            raise ValueError(f"rotation_input must be 'roi' or 'crop', not {self.rotation_input!r}")
        if self.translation_input not in ("heatmap", "crop"):
            raise ValueError(f"translation_input must be 'heatmap' or 'crop', not {self.translation_input!r}")
        if self.segmentation not in ("category", "foreground"):
            raise ValueError(f"segmentation must be 'category' or 'foreground', not {self.segmentation!r}")
        if self.segmentation == "foreground" and self.rotation_input != "crop":
            raise ValueError(
                "segmentation='foreground' names its objects with the crop branch: set rotation_input='crop' too"
            )
        if not 0 <= self.heat_naming < math.inf:
            raise ValueError(f"heat_naming is a weight, a finite number at least 0; got {self.heat_naming}")
        if self.heat_naming and self.segmentation != "foreground":
            raise ValueError(
                "heat_naming weighs the heatmap when the foreground's candidates are named: set segmentation='foreground' too"
            )
        if self.crop.reject and self.segmentation != "foreground":
            raise ValueError(
                "crop.reject adds a 'no object' class to the foreground's classifier: set segmentation='foreground' too"
            )
        if isinstance(self.test_rolls, bool) or not isinstance(self.test_rolls, int) or not 1 <= self.test_rolls <= 36:
            raise ValueError(f"test_rolls is a count of crops, 1 to 36; got {self.test_rolls!r}")
        if self.test_rolls > 1 and self.rotation_input != "crop":
            raise ValueError("test_rolls turns the crop branch's crops: set rotation_input='crop' too")
        opening = self.foreground_opening
        if isinstance(opening, bool) or not isinstance(opening, int) or not 1 <= opening <= 15 or opening % 2 == 0:
            raise ValueError(f"foreground_opening is the odd side of a square, 1 to 15 pixels; got {opening!r}")
        if opening != 3 and self.segmentation != "foreground":
            raise ValueError("foreground_opening cleans the foreground's candidates: set segmentation='foreground' too")
        if self.crop.namer and self.segmentation != "foreground":
            raise ValueError("crop.namer names the foreground's candidates: set segmentation='foreground' too")
        if self.centre_head and self.segmentation != "foreground":
            raise ValueError("centre_head finds the foreground's candidates: set segmentation='foreground' too")
        if self.fine_head and self.segmentation != "foreground":
            raise ValueError("fine_head refines the foreground and its offsets: set segmentation='foreground' too")
        if self.split_merged and self.segmentation != "foreground":
            raise ValueError("split_merged splits the foreground's candidates: set segmentation='foreground' too")
        if not isinstance(self.refine_masks, bool):
            raise ValueError(f"refine_masks is true or false, not {self.refine_masks!r}")
        if self.crop.mask_head and self.translation_input != "crop":
            raise ValueError("crop.mask_head sits on the crop translation: set translation_input='crop' too")
        if self.refine_masks and not self.crop.mask_head:
            raise ValueError(
                "refine_masks reads the crop translation's mask head, which this network has not got: "
                "`python -m caret train-branches --mask-head` trains one"
            )
        if self.translation_input == "crop" and self.rotation_input != "crop":
            raise ValueError("translation_input='crop' is predicted by the crop branch: set rotation_input='crop' too")
        if isinstance(self.zmap_depth, list):  # read back from JSON
            object.__setattr__(self, "zmap_depth", tuple(self.zmap_depth))
        if isinstance(self.zmap_depth, tuple) and len(self.zmap_depth) != self.num_categories:
            raise ValueError(
                f"zmap_depth has one weight per category: {self.num_categories} of them, not {len(self.zmap_depth)}"
            )
        if any(isinstance(w, bool) or not isinstance(w, (int, float)) or not 0 <= w <= 1 for w in self.zmap_weights):
            raise ValueError(
                f"zmap_depth is the z-map's weight in the depth, 0 to 1 (or one such weight per category); got {self.zmap_depth!r}"
            )
        if any(self.zmap_weights) and self.translation_input != "crop":
            raise ValueError(
                "zmap_depth blends the z-map into the crop translation's depth: set translation_input='crop' too"
            )
        if self.rotation_input == "crop" and self.rotation != "6d":
            raise ValueError(
                "the crop rotation branch predicts 6D rotations: use rotation='6d' with rotation_input='crop'"
            )
        if self.roi_size < 4 or self.roi_size & (self.roi_size - 1):
            raise ValueError(f"roi_size must be a power of two >= 4, got {self.roi_size}")
        if (
            min(
                self.num_categories,
                self.width,
                self.refine_channels,
                self.branch_channels,
                self.point_features,
                self.hidden,
            )
            < 1
        ):
            raise ValueError(f"every size in {self} must be positive")
