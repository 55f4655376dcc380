"""Class-agnostic instances: a foreground mask split into objects by centre votes, named by a crop classifier.

The thesis's first stage segments every category (an ``(N + 1)``-class segmentation); one mask per category is
also how it tells objects apart. At CPU scale that segmentation learns slowly while a one-class foreground learns
fast (docs/training.md, rows S). With ``CaretConfig.segmentation = "foreground"`` the first stage instead predicts

* a foreground mask (two classes: background and any category's object; distractors are background), and
* per pixel, the 2D offset from the pixel to the centroid of its object's visible mask (as Panoptic-DeepLab
  does), in units of :data:`OFFSET_UNIT` pixels of the mask's resolution.

Each foreground pixel then votes for the centre ``pixel + offset``; the votes are counted on a coarse grid and the
grid's local maxima are the objects (:func:`group_instances`), so objects that touch in the image (60% of the
objects of a ``test_known`` frame share a connected component with another) still come apart. With
``CaretConfig.centre_head`` the centres are instead the peaks of a class-agnostic centre heatmap of their own
(:func:`centre_targets`, :func:`centre_peaks`; Panoptic-DeepLab's centre prediction), and the votes only choose
each pixel's centre. The crop branch
names each candidate's category from its crop, the per-category origin heatmap can vote beside it
(:func:`heatmap_scores`, ``CaretConfig.heat_naming``), and :func:`assign_slots` gives every category slot the
candidate it scores highest (a linear assignment: one object per slot, one slot per object).

Pixel coordinates follow the project's convention (pixel centres at integers) at the mask's own resolution.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment
from torch import Tensor

OFFSET_UNIT = 16.0
"""Offsets are predicted in units of this many pixels of the mask's resolution (so most lie in [-2, 2])."""

CENTRE_SIGMA = 3.0
"""The centre heatmap's Gaussians (``CaretConfig.centre_head``), pixels of the mask's resolution (H/2): 6 pixels of
the image, as Panoptic-DeepLab's 8 at its scale."""


def _visible_centroids(instance: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The centroid of each object's visible pixels: ``centres`` (B, M, 2) ``(u, v)`` pixels, ``count`` (B, M) its
    pixels, ``labels`` (B, h, w) each pixel's object (0 where none; see ``instance >= 0``); M = the largest label + 1."""
    B, h, w = instance.shape
    valid = instance >= 0
    labels = torch.where(valid, instance.long(), 0)
    M = int(labels.max()) + 1 if valid.any() else 1
    v, u = torch.meshgrid(
        torch.arange(h, device=instance.device), torch.arange(w, device=instance.device), indexing="ij"
    )
    flat = (
        labels + M * torch.arange(B, device=instance.device)[:, None, None]
    ).flatten()  # one bin per (frame, object)
    weight = valid.flatten().float()
    count = torch.zeros(B * M, device=instance.device).index_add_(0, flat, weight)
    sums = [
        torch.zeros(B * M, device=instance.device).index_add_(0, flat, weight * c.expand(B, h, w).flatten().float())
        for c in (u, v)
    ]
    centres = torch.stack(sums, -1) / count.clamp_min(1)[:, None]  # (B * M, 2)
    return centres.view(B, M, 2), count.view(B, M), labels


def centroid_offsets(instance: Tensor) -> tuple[Tensor, Tensor]:
    """Offset targets: from every pixel of an object to the centroid of the object's pixels.

    Args:
        instance: (B, h, w) integer labels, the object visible at each pixel (-1: none), at the mask's resolution.

    Returns:
        ``offsets`` (B, 2, h, w) float32 ``(du, dv)`` in units of :data:`OFFSET_UNIT` pixels (0 off the objects),
        and ``valid`` (B, h, w) bool, the pixels that have an object.
    """
    B, h, w = instance.shape
    valid = instance >= 0
    centres, _, labels = _visible_centroids(instance)
    v, u = torch.meshgrid(
        torch.arange(h, device=instance.device), torch.arange(w, device=instance.device), indexing="ij"
    )
    target = centres.gather(1, labels.flatten(1)[..., None].expand(-1, -1, 2)).view(B, h, w, 2)  # each pixel's centroid
    offsets = (target - torch.stack((u, v), -1).float()).permute(0, 3, 1, 2) / OFFSET_UNIT
    return offsets * valid[:, None], valid


def centre_targets(instance: Tensor, sigma: float = CENTRE_SIGMA) -> Tensor:
    """Centre-heatmap targets: a Gaussian of ``sigma`` pixels around the centroid of each object's visible pixels,
    exactly 1 at the pixel nearest it (combined by maximum), for :func:`caret.losses.focal_loss`.

    Args:
        instance: (B, h, w) integer labels, the object visible at each pixel (-1: none), at the mask's resolution.
        sigma: the Gaussian's standard deviation, pixels of that resolution.

    Returns:
        (B, 1, h, w) float32 in [0, 1].
    """
    B, h, w = instance.shape
    centres, count, _ = _visible_centroids(instance)
    peak = centres.round()  # (B, M, 2): the pixel holding each centroid (inside the image: a mean of its pixels)
    grid_u = torch.arange(w, device=instance.device, dtype=torch.float32)
    grid_v = torch.arange(h, device=instance.device, dtype=torch.float32)
    gu = torch.exp(-((grid_u - peak[..., 0:1]) ** 2) / (2 * sigma**2))  # (B, M, w)
    gv = torch.exp(-((grid_v - peak[..., 1:2]) ** 2) / (2 * sigma**2))  # (B, M, h)
    blobs = gv[..., :, None] * gu[..., None, :] * (count > 0)[..., None, None]  # (B, M, h, w)
    return blobs.amax(1, keepdim=True)


def centre_peaks(centre_logits: Tensor, count: int, threshold: float = 0.1, window: int = 5) -> tuple[Tensor, Tensor]:
    """The objects' centres from a centre heatmap: its local maxima over ``window x window`` pixels with a
    probability of at least ``threshold``, the most probable first (Panoptic-DeepLab's reading).

    Args:
        centre_logits: (B, 1, h, w) logits.
        count: M, the most centres per image.
        threshold: the least probability (sigmoid) of a centre.
        window: side (odd) of the window a centre must be the maximum of, pixels.

    Returns:
        ``centres`` (B, M', 2) ``(u, v)`` pixels and ``valid`` (B, M') bool (False where there are fewer), with
        M' = min(M, h * w), as :func:`group_instances` takes them.
    """
    w = centre_logits.shape[-1]
    probability = torch.sigmoid(centre_logits.float())[:, 0]  # (B, h, w)
    maximum = F.max_pool2d(probability[:, None], window, stride=1, padding=window // 2)[:, 0]
    score = torch.where(
        (probability == maximum) & (probability >= threshold), probability, torch.zeros_like(probability)
    ).flatten(1)
    top, where = score.topk(min(count, score.shape[1]), dim=1)  # (B, M')
    centres = torch.stack(((where % w).float(), torch.div(where, w, rounding_mode="floor").float()), -1)
    return centres, top > 0


def foreground_mask(seg_logits: Tensor, open_kernel: int = 3) -> Tensor:
    """The foreground of a two-class segmentation, cleaned by a morphological opening (as
    :func:`caret.decode.category_masks`).

    Args:
        seg_logits: (B, 2, h, w), channel 0 the background.
        open_kernel: side of the square structuring element (odd); 1 disables the opening.

    Returns:
        (B, h, w) bool.
    """
    mask = (seg_logits[:, 1] > seg_logits[:, 0]).float()[:, None]
    if open_kernel > 1:
        pad = open_kernel // 2
        mask = F.max_pool2d(
            -F.max_pool2d(-mask, open_kernel, stride=1, padding=pad), open_kernel, stride=1, padding=pad
        )
    return mask[:, 0] > 0.5


def centre_votes(offsets: Tensor) -> Tensor:
    """Each pixel's vote for its object's centre, ``pixel + offset``.

    Args:
        offsets: (B, 2, h, w) predicted offsets in units of :data:`OFFSET_UNIT` pixels.

    Returns:
        (B, 2, h, w) float32 ``(u, v)`` pixels of the same resolution.
    """
    h, w = offsets.shape[-2:]
    grid = dict(device=offsets.device, dtype=torch.float32)
    v, u = torch.meshgrid(torch.arange(h, **grid), torch.arange(w, **grid), indexing="ij")
    return torch.stack((u, v), 0) + offsets.float() * OFFSET_UNIT


def group_instances(
    foreground: Tensor,
    offsets: Tensor,
    count: int,
    cell: int = 4,
    min_votes: int = 12,
    max_distance: float | None = None,
    centres: tuple[Tensor, Tensor] | None = None,
) -> tuple[Tensor, Tensor]:
    """Split a foreground into at most ``count`` objects by their pixels' centre votes.

    Every foreground pixel votes for ``pixel + offset``; the votes are counted in ``cell x cell`` cells; the cells that are a
    local maximum (3 x 3) of the counts smoothed by a tent and have at least ``min_votes`` votes within 3 x 3 cells
    are the candidate centres, most votes first (or the ``centres`` given, e.g. :func:`centre_peaks`). Each foreground
    pixel joins the centre nearest to its vote (when that is within ``max_distance``).

    Args:
        foreground: (B, h, w) bool.
        offsets: (B, 2, h, w) predicted offsets in units of :data:`OFFSET_UNIT` pixels.
        count: M, the most candidates per image.
        cell: side of a vote cell, pixels.
        min_votes: fewest votes (pixels) a candidate needs.
        max_distance: pixels whose vote lies farther than this (pixels) from every centre join no candidate
            (stray foreground would otherwise swell a candidate's box); ``None``: no limit.
        centres: ``(centres (B, M', 2) (u, v) pixels, valid (B, M') bool)``, the candidates' centres, most
            confident first, instead of the densest cells of votes (``cell`` and ``min_votes`` then do nothing).

    Returns:
        ``masks`` (B, M, h, w) bool, one object per candidate (empty where there are fewer), and ``valid``
        (B, M) bool.
    """
    if max_distance is not None and not max_distance > 0:
        raise ValueError(f"max_distance must be > 0 pixels (or None), not {max_distance}")
    B, h, w = foreground.shape
    device = foreground.device
    votes = centre_votes(offsets)
    if centres is None:
        centres = _densest_votes(foreground, votes, count, cell, min_votes)
    centres, valid = centres[0][:, :count], centres[1][:, :count]
    distance = (votes.flatten(2).transpose(1, 2)[:, :, None] - centres[:, None]).norm(dim=-1)  # (B, h * w, M')
    distance = torch.where(valid[:, None], distance, torch.full_like(distance, float("inf")))
    closest, nearest = distance.min(-1)
    near = foreground if max_distance is None else foreground & (closest.view(B, h, w) <= max_distance)
    masks = (
        (nearest.view(B, h, w)[:, None] == torch.arange(valid.shape[1], device=device)[None, :, None, None])
        & near[:, None]
        & valid[..., None, None]
    )
    if masks.shape[1] < count:  # fewer cells than candidates asked for
        masks = torch.cat((masks, masks.new_zeros(B, count - masks.shape[1], h, w)), 1)
        valid = torch.cat((valid, valid.new_zeros(B, count - valid.shape[1])), 1)
    return masks, valid & masks.flatten(2).any(-1)


def _densest_votes(foreground: Tensor, votes: Tensor, count: int, cell: int, min_votes: int) -> tuple[Tensor, Tensor]:
    """:func:`group_instances`'s centres from its votes (B, 2, h, w): ``centres`` (B, M', 2) pixels, ``valid`` (B, M')."""
    B, h, w = foreground.shape
    device = foreground.device
    gh, gw = (
        h // cell + 1,
        w // cell + 1,
    )  # cells centred on multiples of ``cell``: the last one holds votes up to w - 0.5
    cu = (votes[:, 0] / cell).round().long().clamp(0, gw - 1)
    cv = (votes[:, 1] / cell).round().long().clamp(0, gh - 1)
    index = (cv * gw + cu + gh * gw * torch.arange(B, device=device)[:, None, None]).flatten()
    grid = torch.zeros(B * gh * gw, device=device).index_add_(0, index, foreground.flatten().float()).view(B, 1, gh, gw)
    grid = grid.double()  # whole counts: float64 keeps them and the tie-break below exact
    votes_near = F.conv2d(
        grid, torch.ones(1, 1, 3, 3, dtype=grid.dtype, device=device), padding=1
    )  # votes within 3 x 3 cells
    tent = torch.tensor([1.0, 2.0, 1.0], dtype=grid.dtype, device=device)
    smooth = F.conv2d(grid, (tent[:, None] * tent[None, :] / 4)[None, None], padding=1)  # peaks at the densest cell
    smooth = (
        smooth + torch.arange(gh * gw, device=device, dtype=grid.dtype).view(1, 1, gh, gw) * 1e-6
    )  # no plateaus: one peak each
    peaks = (smooth == F.max_pool2d(smooth, 3, stride=1, padding=1)) & (votes_near >= min_votes)
    score = torch.where(peaks, votes_near, torch.zeros_like(votes_near)).flatten(1)  # (B, gh * gw)
    top, where = score.topk(min(count, score.shape[1]), dim=1)  # (B, M')
    valid = top > 0
    centres = (
        torch.stack(((where % gw).float(), torch.div(where, gw, rounding_mode="floor").float()), -1) * cell
    )  # (B, M', 2)
    return centres, valid


def split_in_two(votes: Tensor, mask: Tensor, min_separation: float = 0.0, iterations: int = 10) -> Tensor:
    """Split one candidate in two by its pixels' centre votes: 2-means over the votes (Lloyd's steps from the vote
    farthest from their mean and the vote farthest from that one), for two objects whose votes fused into one centre.

    Args:
        votes: (2, h, w) ``(u, v)`` centre votes, pixels (:func:`centre_votes`).
        mask: (h, w) bool, the candidate.
        min_separation: the least distance (pixels) between the two clusters' mean votes: one object's votes,
            which spread where they fall short of its centre, part less than two objects' do.
        iterations: Lloyd's steps at most.

    Returns:
        (h, w) bool, the pixels of ``mask`` in the second cluster (the one around the farther start); empty where the
        votes do not part (fewer than two distinct votes, or means closer than ``min_separation``).
    """
    if iterations < 1:
        raise ValueError(f"iterations must be at least 1, not {iterations}")
    points = votes.permute(1, 2, 0)[mask]  # (P, 2)
    part = torch.zeros_like(mask)
    if len(points) < 2:
        return part
    a = points[(points - points.mean(0)).norm(dim=1).argmax()]
    b = points[(points - a).norm(dim=1).argmax()]
    for _ in range(iterations):
        second = (points - b).norm(dim=1) < (points - a).norm(dim=1)
        if second.all() or not second.any():
            return part
        a, b = points[~second].mean(0), points[second].mean(0)
    if (a - b).norm() < min_separation:
        return part
    part[mask] = second
    return part


def split_alternatives(
    candidates: Tensor, valid: Tensor, votes: Tensor, images: Tensor, min_part: int, min_separation: float = 0.0
) -> tuple[Tensor, Tensor, Tensor]:
    """Every way of splitting one candidate of an image in two (:func:`split_in_two`), for images whose objects
    outnumber their candidates (two touching objects' votes fused into one centre).

    The split candidate keeps its first part, the second part takes the image's first empty candidate row.

    Args:
        candidates: (B, M, h, w) bool and ``valid`` (B, M) bool, from :func:`group_instances`.
        votes: (B, 2, h, w) centre votes, pixels (:func:`centre_votes`).
        images: (B,) bool, the images to split candidates of (each needs an empty row: ``valid`` not all True).
        min_part: fewest pixels each part of a split must have.
        min_separation: :func:`split_in_two`'s, pixels.

    Returns:
        ``alternatives`` (A, M, h, w) bool, their ``valid`` (A, M) bool and ``image`` (A,) int64, the image each
        alternative is one of (A = 0 where none splits).
    """
    alternatives, alternative_valid, image = [], [], []
    for b in (images & ~valid.all(1)).nonzero()[:, 0].tolist():
        free = int((~valid[b]).nonzero()[0, 0])
        for m in valid[b].nonzero()[:, 0].tolist():
            part = split_in_two(votes[b], candidates[b, m], min_separation)
            if min(int(part.sum()), int((candidates[b, m] & ~part).sum())) < min_part:
                continue
            alternative, alternative_ok = candidates[b].clone(), valid[b].clone()
            alternative[m] &= ~part
            alternative[free], alternative_ok[free] = part, True
            alternatives.append(alternative)
            alternative_valid.append(alternative_ok)
            image.append(b)
    if not image:
        return candidates[:0], valid[:0], torch.zeros(0, dtype=torch.long, device=valid.device)
    return torch.stack(alternatives), torch.stack(alternative_valid), torch.tensor(image, device=valid.device)


def heatmap_scores(heatmap_logits: Tensor, candidates: Tensor) -> Tensor:
    """How strongly each category's origin heatmap marks each candidate: the largest log-probability
    (``logsigmoid``) of category ``n``'s heatmap over the cells that candidate ``m`` touches.

    The first stage's heatmap is per category (it marks where each category's canonical origin projects), so it
    names the objects independently of the crop classifier: :func:`assign_slots` adds it to the classifier's
    log-probabilities with the weight ``CaretConfig.heat_naming``.

    Args:
        heatmap_logits: (B, N, h', w') the per-category heatmap logits (CaRET: H/8).
        candidates: (B, M, h, w) bool candidate masks (CaRET: H/2); a heatmap cell counts for a candidate that
            covers any pixel of it.

    Returns:
        (B, M, N) log-probabilities (at most 0); ``-1e4`` for an empty candidate.
    """
    B, M = candidates.shape[:2]
    cells = (
        F.adaptive_max_pool2d(candidates.flatten(0, 1)[:, None].float(), heatmap_logits.shape[-2:]) > 0
    )  # (B * M, 1, h', w')
    cells = cells.view(B, M, 1, *heatmap_logits.shape[-2:])
    log_p = F.logsigmoid(heatmap_logits.float())[:, None]  # (B, 1, N, h', w')
    return torch.where(cells, log_p, torch.tensor(-1e4, device=log_p.device)).flatten(3).amax(-1)


def assign_slots(
    category_logits: Tensor, valid: Tensor, slots: int, extra: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Give each category slot the candidate its classifier prefers, one candidate per slot.

    The assignment maximises the summed log-probability of the chosen (candidate, category) pairs, plus
    ``extra`` where given (scipy's ``linear_sum_assignment``, per image).

    Args:
        category_logits: (B, M, N) the crop classifier's logits of each candidate, or (B, M, N + 1) with a "no
            object" class last (its probability lowers every category's).
        valid: (B, M) bool, the candidates that exist.
        slots: N, the category slots to fill.
        extra: (B, M, N) scores of other cues to add (e.g. ``weight * heatmap_scores(...)``).

    Returns:
        ``index`` (B, N) the candidate of each slot (0 where none) and ``found`` (B, N) bool.
    """
    B = category_logits.shape[0]
    log_p = _naming_log_p(category_logits, slots, extra).detach().cpu().numpy()
    keep = valid.cpu().numpy()
    index, found = np.zeros((B, slots), dtype=np.int64), np.zeros((B, slots), dtype=bool)
    for b in range(B):
        candidates = np.flatnonzero(keep[b])
        if len(candidates) == 0:
            continue
        rows, cols = linear_sum_assignment(-log_p[b, candidates])
        index[b, cols], found[b, cols] = candidates[rows], True
    return torch.from_numpy(index).to(category_logits.device), torch.from_numpy(found).to(category_logits.device)


def _naming_log_p(category_logits: Tensor, slots: int, extra: Tensor | None) -> Tensor:
    """:func:`assign_slots`'s scores of each (candidate, slot) pair: (B, M, N [+ 1]) logits -> (B, M, slots)."""
    log_p = category_logits.float().log_softmax(-1)[..., :slots]
    log_p = log_p if extra is None else log_p + extra.float()
    return torch.nan_to_num(log_p, nan=-1e9, neginf=-1e9)  # a diverged model: no pair preferred, none NaN


def assignment_score(category_logits: Tensor, index: Tensor, found: Tensor, extra: Tensor | None = None) -> Tensor:
    """The summed score of an assignment of :func:`assign_slots`: how likely the slots' names are.

    Args:
        category_logits: (B, M, N) or (B, M, N + 1) logits, as :func:`assign_slots` takes them.
        index: (B, N) the candidate of each slot and ``found`` (B, N) bool, as :func:`assign_slots` returns them.
        extra: (B, M, N) the other cues' scores :func:`assign_slots` added, if any.

    Returns:
        (B,) float32: the summed log-probabilities (plus ``extra``) of the found slots' pairs (0 where none is found;
        -1e9 a pair for a diverged model's NaN logits).
    """
    log_p = _naming_log_p(category_logits, index.shape[1], extra)  # (B, M, N)
    chosen = log_p.gather(1, index[:, None]).squeeze(1)  # (B, N): slot n's score of its candidate
    return torch.where(found, chosen, torch.zeros_like(chosen)).sum(1)


def _match_by_iou(candidates: Tensor, truth: Tensor, min_iou: float) -> tuple[Tensor, Tensor, Tensor]:
    """One candidate per true object by a linear assignment maximising the summed IoU: ``index`` (B, N) the
    candidate of each object, ``matched`` (B, N) bool (IoU >= ``min_iou``) and ``claimed`` (B, M) bool."""
    inter = torch.einsum("bmhw,bnhw->bnm", candidates.float(), truth.float())  # (B, N, M)
    union = candidates.flatten(2).sum(-1)[:, None, :] + truth.flatten(2).sum(-1)[..., None] - inter
    iou = (inter / union.clamp_min(1)).detach().cpu().numpy()
    index, matched = np.zeros(iou.shape[:2], dtype=np.int64), np.zeros(iou.shape[:2], dtype=bool)
    claimed = np.zeros((iou.shape[0], iou.shape[2]), dtype=bool)
    for b in range(iou.shape[0]):
        objects, picked = linear_sum_assignment(-iou[b])
        good = iou[b, objects, picked] >= min_iou
        index[b, objects[good]], matched[b, objects[good]], claimed[b, picked[good]] = picked[good], True, True
    device = truth.device
    return (
        torch.from_numpy(index).to(device),
        torch.from_numpy(matched).to(device),
        torch.from_numpy(claimed).to(device),
    )


def match_to_truth(candidates: Tensor, truth: Tensor, min_iou: float = 0.25) -> tuple[Tensor, Tensor, Tensor]:
    """For each true object, a candidate of its own that overlaps it (intersection over union) by at least
    ``min_iou``, one candidate per object (a linear assignment maximising the summed IoU, so a candidate that
    merges two objects goes to one of them); the true mask elsewhere. Training crops cut at these masks look
    like the test time's, and keep their true labels.

    Args:
        candidates: (B, M, h, w) bool, from :func:`group_instances`.
        truth: (B, N, h, w) bool, each category slot's true mask (empty where absent).
        min_iou: least overlap for a candidate to stand in for its object.

    Returns:
        ``masks`` (B, N, h, w) bool, ``matched`` (B, N) bool (False: the true mask was kept) and ``claimed``
        (B, M) bool, the candidates that stand in for an object (the others are distractors, fragments or
        duplicates: a classifier with a "no object" class learns them as such).
    """
    index, matched, claimed = _match_by_iou(candidates, truth, min_iou)
    chosen = candidates.gather(1, index[..., None, None].expand(-1, -1, *candidates.shape[-2:]))
    return torch.where(matched[..., None, None], chosen, truth), matched, claimed


def candidate_labels(
    candidates: Tensor, valid: Tensor, objects: Tensor, category: Tensor, num_categories: int, min_iou: float = 0.25
) -> Tensor:
    """What each candidate stands for, as a label for the classifier that names them: the category of the
    annotated object it is matched to (one candidate per object, :func:`match_to_truth`'s assignment over all
    the objects of the frame), or "no object" (a distractor, a fragment, a duplicate).

    Args:
        candidates: (B, M, h, w) bool and ``valid`` (B, M) bool, from :func:`group_instances`.
        objects: (B, A, h, w) bool, the visible mask of each annotated object (empty for padding).
        category: (B, A) class ids 1..N of the objects (0: padding).
        num_categories: N.
        min_iou: least overlap for a candidate to stand in for its object.

    Returns:
        (B, M) int64: ``0..N-1`` the category (class id - 1), ``N`` "no object", ``-1`` no candidate.
    """
    index, matched, _ = _match_by_iou(candidates, objects & (category > 0)[..., None, None], min_iou)
    labels = torch.where(valid, num_categories, -1)
    b, a = matched.nonzero(as_tuple=True)
    labels[b, index[b, a]] = category[b, a].long() - 1
    return labels
