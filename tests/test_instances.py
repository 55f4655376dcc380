"""caret.instances: centre-offset targets, splitting a foreground into touching objects, slot assignment."""

import pytest
import torch

from caret.instances import (
    OFFSET_UNIT,
    assign_slots,
    assignment_score,
    centre_peaks,
    centre_targets,
    centre_votes,
    centroid_offsets,
    foreground_mask,
    group_instances,
    heatmap_scores,
    match_to_truth,
    split_alternatives,
    split_in_two,
)


def touching_blocks():
    """Two rectangles that share an edge (one connected foreground) and a lone square."""
    labels = torch.full((1, 48, 48), -1)
    labels[0, 10:20, 5:15] = 0
    labels[0, 10:20, 15:27] = 1  # touches object 0 along column 15
    labels[0, 35:43, 35:43] = 2
    return labels


def test_offsets_point_at_each_objects_centroid():
    labels = touching_blocks()
    offsets, valid = centroid_offsets(labels)
    assert valid.sum() == 100 + 120 + 64
    v, u = torch.meshgrid(torch.arange(48.0), torch.arange(48.0), indexing="ij")
    for j, centre in enumerate([(9.5, 14.5), (20.5, 14.5), (38.5, 38.5)]):
        inside = labels[0] == j
        votes_u = u[inside] + offsets[0, 0][inside] * OFFSET_UNIT
        votes_v = v[inside] + offsets[0, 1][inside] * OFFSET_UNIT
        torch.testing.assert_close(votes_u, torch.full_like(votes_u, centre[0]))
        torch.testing.assert_close(votes_v, torch.full_like(votes_v, centre[1]))
    assert (offsets[0][:, ~valid[0]] == 0).all()


def test_touching_objects_come_apart_from_their_votes():
    labels = touching_blocks()
    offsets, valid = centroid_offsets(labels)
    noisy = offsets + 0.5 / OFFSET_UNIT * torch.randn(
        offsets.shape, generator=torch.Generator().manual_seed(0)
    )  # half a pixel
    masks, found = group_instances(valid, noisy * valid[:, None], count=5, cell=2)
    assert masks.shape == (1, 5, 48, 48) and found.sum() == 3  # three objects, not one per component
    for j in range(3):
        truth = labels[0] == j
        iou = (masks[0] & truth).flatten(1).sum(1) / (masks[0] | truth).flatten(1).sum(1)
        assert iou.max() > 0.95, (j, iou)
    assert not (masks[0].sum(0) > 1).any()  # every pixel belongs to one object at most


def test_centre_targets_peak_at_each_objects_visible_centroid():
    target = centre_targets(touching_blocks(), sigma=2.0)
    assert target.shape == (1, 1, 48, 48) and float(target.max()) == 1.0
    peaks = (
        (target[0, 0] == 1).nonzero().tolist()
    )  # (v, u): the centroids (9.5, 14.5), (20.5, 14.5), (38.5, 38.5) rounded
    assert sorted(peaks) == sorted([[14, 10], [14, 20], [38, 38]])  # round half to even
    assert abs(float(target[0, 0, 14, 12]) - float(torch.exp(torch.tensor(-4.0 / 8.0)))) < 1e-6  # 2 pixels from a peak
    assert float(centre_targets(torch.full((2, 8, 8), -1), 2.0).abs().sum()) == 0.0  # no objects, no centres


def test_centres_from_the_centre_heatmap_split_objects_whose_votes_fuse():
    labels = torch.full((1, 48, 48), -1)
    labels[0, 10:20, 5:15] = 0
    labels[0, 10:20, 15:25] = 1  # touching, centroids 10 pixels apart
    offsets, valid = centroid_offsets(labels)
    shrunk = offsets * 0.2  # votes that fall short of the centroids fuse into one dense cell between them
    merged, found = group_instances(valid, shrunk, count=4, cell=8)
    assert found.sum() == 1
    logits = torch.logit(centre_targets(labels, sigma=2.0).clamp(1e-4, 1 - 1e-4))
    centres = centre_peaks(logits, count=4)
    assert centres[1].tolist() == [[True, True, False, False]]
    masks, found = group_instances(valid, shrunk, count=4, centres=centres)
    assert found.sum() == 2
    for j in range(2):
        iou = (masks[0] & (labels[0] == j)).flatten(1).sum(1) / (masks[0] | (labels[0] == j)).flatten(1).sum(1)
        assert iou.max() > 0.95, (j, iou)
    assert not (masks[0].sum(0) > 1).any()


def test_centre_peaks_keep_local_maxima_above_the_threshold_most_probable_first():
    probability = torch.full((1, 1, 20, 20), 0.01)
    probability[0, 0, 5, 5], probability[0, 0, 5, 7] = 0.9, 0.5  # within one 5 x 5 window: only the first is a centre
    probability[0, 0, 15, 12] = 0.6
    probability[0, 0, 2, 17] = 0.05  # a maximum under the threshold
    centres, valid = centre_peaks(torch.logit(probability), count=4)
    assert valid.tolist() == [[True, True, False, False]]
    assert centres[0, :2].tolist() == [[5.0, 5.0], [12.0, 15.0]]  # (u, v)


def test_too_few_votes_make_no_object():
    labels = torch.full((1, 32, 32), -1)
    labels[0, 3:5, 3:5] = 0  # 4 pixels, under min_votes
    offsets, valid = centroid_offsets(labels)
    masks, found = group_instances(valid, offsets, count=2, min_votes=12)
    assert not found.any() and not masks.any()


def test_stray_foreground_far_from_every_centre_joins_no_object_within_max_distance():
    labels = touching_blocks()
    offsets, valid = centroid_offsets(labels)
    foreground = valid.clone()
    foreground[0, 44:46, 2:4] = True  # 4 stray pixels (too few to be an object) that vote where they stand
    unlimited, _ = group_instances(foreground, offsets, count=5, cell=2)
    assert unlimited[0, :, 44:46, 2:4].any(0).all()  # they swell the nearest object's box across the image
    limited, found = group_instances(foreground, offsets, count=5, cell=2, max_distance=8.0)
    assert found.sum() == 3 and not limited[0, :, 44:46, 2:4].any()
    assert torch.equal(limited.any(1), valid)  # the objects' own pixels all stay


def test_foreground_mask_is_opened():
    logits = torch.zeros(1, 2, 16, 16)
    logits[0, 1, 2:8, 2:8] = 5
    logits[0, 1, 12, 12] = 5  # a stray pixel
    mask = foreground_mask(logits)
    assert mask[0, 2:8, 2:8].all() and mask.sum() == 36


def test_assign_slots_is_one_to_one_and_prefers_the_classifier():
    # three candidates (one invalid); candidate 0 looks like category 2, candidate 2 like 0 and 2 a bit
    logits = torch.tensor([[[0.0, 0.0, 5.0], [9.0, 0.0, 0.0], [3.0, 0.0, 2.0]]])
    index, found = assign_slots(logits, torch.tensor([[True, False, True]]), slots=3)
    assert found.tolist() == [[True, False, True]]
    assert index[0, 0] == 2 and index[0, 2] == 0  # not candidate 1: it does not exist
    index, found = assign_slots(logits, torch.tensor([[False, False, False]]), slots=3)
    assert not found.any()
    # a "no object" class last: with more candidates than slots, one that is most likely no object is left out
    with_none = torch.tensor(
        [[[2.0, 0.0, 5.0], [1.0, 0.0, -5.0], [0.0, 3.0, -5.0]]]
    )  # candidate 0 looks like 0 but is no object
    index, found = assign_slots(with_none, torch.ones(1, 3, dtype=torch.bool), slots=2)
    assert index.shape == (1, 2) and index.tolist() == [[1, 2]] and found.all()
    assert assign_slots(with_none[..., :2], torch.ones(1, 3, dtype=torch.bool), slots=2)[0].tolist() == [
        [0, 2]
    ]  # without it: taken


def test_heatmap_scores_read_each_categorys_heatmap_inside_each_candidate():
    candidates = torch.zeros(1, 3, 16, 16, dtype=torch.bool)
    candidates[0, 0, 0:4, 0:4] = True  # cells (0-1, 0-1) of a 2x coarser heatmap
    candidates[0, 0, 0, 4] = True  # one pixel of cell (0, 2): a cell counts where the candidate covers any pixel of it
    candidates[0, 1, 10:12, 10:12] = True  # cell (5, 5)
    logits = torch.full((1, 2, 8, 8), -6.0)
    logits[0, 0, 0, 2] = 4.0  # category 0's peak, in candidate 0's partly covered cell
    logits[0, 1, 5, 5] = 1.0  # category 1's, in candidate 1
    logits[0, 1, 7, 7] = 9.0  # a higher peak of category 1 in no candidate
    logits[0, 1, 0, 3] = 9.0  # and one beside candidate 0's cells, not in them
    scores = heatmap_scores(logits, candidates)
    assert scores.shape == (1, 3, 2)
    assert torch.allclose(scores[0, 0], torch.nn.functional.logsigmoid(torch.tensor([4.0, -6.0])))
    assert torch.allclose(scores[0, 1], torch.nn.functional.logsigmoid(torch.tensor([-6.0, 1.0])))
    assert (scores[0, 2] == -1e4).all()  # an empty candidate


def test_assign_slots_adds_other_cues_to_the_classifier():
    logits = torch.tensor([[[2.0, 1.0], [2.0, 1.5]]])  # both candidates look like category 0, the second a bit like 1
    index, _ = assign_slots(logits, torch.ones(1, 2, dtype=torch.bool), slots=2)
    assert index.tolist() == [[0, 1]]
    heat = torch.tensor(
        [[[-5.0, 0.0], [0.0, -5.0]]]
    )  # the heatmap says: candidate 0 is category 1, candidate 1 category 0
    index, _ = assign_slots(logits, torch.ones(1, 2, dtype=torch.bool), slots=2, extra=heat)
    assert index.tolist() == [[1, 0]]
    # with a "no object" class: the cue adds to the N categories' log-probabilities (softmax over N + 1)
    with_none = torch.tensor([[[2.0, 1.0, 0.0], [2.0, 1.5, 0.0], [0.0, 0.0, 0.0]]])
    assert assign_slots(with_none, torch.ones(1, 3, dtype=torch.bool), slots=2)[0].tolist() == [[0, 1]]
    index, _ = assign_slots(
        with_none, torch.ones(1, 3, dtype=torch.bool), slots=2, extra=torch.cat((heat, torch.full((1, 1, 2), -9.0)), 1)
    )
    assert index.tolist() == [[1, 0]]


def test_match_to_truth_takes_the_best_overlap_or_keeps_the_truth():
    truth = torch.zeros(1, 3, 16, 16, dtype=torch.bool)
    truth[0, 0, 0:8, 0:8] = True
    truth[0, 1, 8:16, 8:16] = True
    truth[0, 2, 0:4, 12:16] = True
    candidates = torch.zeros(1, 2, 16, 16, dtype=torch.bool)
    candidates[0, 0, 9:16, 9:16] = True  # most of object 1
    candidates[0, 1, 0:8, 0:3] = True  # a sliver of object 0: IoU 24/64 = 0.375
    masks, matched, claimed = match_to_truth(candidates, truth, min_iou=0.25)
    assert matched.tolist() == [[True, True, False]] and claimed.tolist() == [[True, True]]
    assert torch.equal(masks[0, 0], candidates[0, 1]) and torch.equal(masks[0, 1], candidates[0, 0])
    assert torch.equal(masks[0, 2], truth[0, 2])  # nothing overlaps it: the true mask stays
    masks, matched, claimed = match_to_truth(candidates, truth, min_iou=0.5)
    assert matched.tolist() == [[False, True, False]] and torch.equal(masks[0, 0], truth[0, 0])
    assert claimed.tolist() == [[True, False]]  # the sliver stands in for nothing: a "no object" crop


def test_a_merged_candidate_goes_to_one_object_only():
    truth = torch.zeros(1, 2, 16, 16, dtype=torch.bool)
    truth[0, 0, 4:12, 0:8] = True
    truth[0, 1, 4:12, 8:14] = True  # touches object 0
    merged = (truth[0, 0] | truth[0, 1])[None, None]  # one candidate over both: IoU 0.57 and 0.43
    masks, matched, claimed = match_to_truth(merged, truth, min_iou=0.25)
    assert matched.tolist() == [[True, False]]
    assert torch.equal(masks[0, 0], merged[0, 0]) and torch.equal(masks[0, 1], truth[0, 1])  # object 1 keeps its own


def test_assign_slots_survives_non_finite_logits():
    index, found = assign_slots(torch.full((1, 2, 3), float("nan")), torch.tensor([[True, True]]), slots=3)
    assert found.sum() == 2


def test_votes_split_evenly_between_two_cells_make_one_object():
    """Hundreds of votes on two neighbouring cells in equal numbers: one peak (the tie is broken exactly)."""
    foreground = torch.zeros(1, 48, 48, dtype=torch.bool)
    foreground[0, 0:30, 0:20] = True  # 600 pixels
    v, u = torch.meshgrid(torch.arange(48.0), torch.arange(48.0), indexing="ij")
    target_u = torch.where(u < 10, 20.0, 22.0)  # half the pixels vote for (20, 24), half for (22, 24)
    offsets = torch.stack((target_u - u, 24.0 - v))[None] / OFFSET_UNIT
    masks, found = group_instances(foreground, offsets * foreground[:, None], count=3, cell=2)
    assert found.sum() == 1 and masks[0][found[0]].sum() == 600


def test_a_border_cell_needs_as_many_votes_as_any_other():
    foreground = torch.zeros(1, 32, 32, dtype=torch.bool)
    foreground[0, 0:2, 0:3] = True  # 6 pixels voting into the corner cell
    masks, found = group_instances(foreground, torch.zeros(1, 2, 32, 32), count=2, cell=2, min_votes=12)
    assert not found.any()


def fused_pair():
    """Two touching rectangles whose votes fall short and fuse into one candidate (as two touching objects' votes
    do when their centres lie close), and a lone square: ``labels``, ``valid`` (1, 48, 48), the shrunken offsets."""
    labels = touching_blocks()
    offsets, valid = centroid_offsets(labels)
    return labels, valid, offsets * 0.3


def test_split_in_two_parts_two_objects_whose_votes_fused():
    labels, valid, shrunk = fused_pair()
    candidates, found = group_instances(valid, shrunk, count=4, cell=8)
    assert found.sum() == 2  # the pair is one candidate
    pair = candidates[0][(candidates[0] & (labels[0] == 0)).flatten(1).any(1)][0]
    part = split_in_two(centre_votes(shrunk)[0], pair)
    assert (part <= pair).all() and part.any() and (pair & ~part).any()
    ious = [
        float((p & (labels[0] == j)).sum() / (p | (labels[0] == j)).sum()) for p in (part, pair & ~part) for j in (0, 1)
    ]
    assert max(ious[0], ious[1]) > 0.95 and max(ious[2], ious[3]) > 0.95  # each part is one object
    exact, _ = centroid_offsets(labels)
    assert not split_in_two(centre_votes(exact)[0], labels[0] == 0).any()  # one object's votes agree: no split
    short = centre_votes(exact * 0.8)[0]  # one object's votes a little short: they spread over 2 pixels
    assert split_in_two(short, labels[0] == 0).any()  # 2-means parts any spread...
    assert not split_in_two(short, labels[0] == 0, min_separation=2.5).any()  # ...into means under 2.5 pixels apart
    assert torch.equal(
        split_in_two(centre_votes(shrunk)[0], pair, min_separation=2.5), part
    )  # two objects' are farther


def test_split_alternatives_split_each_candidate_of_an_image_short_of_objects():
    labels, valid, shrunk = fused_pair()
    candidates, found = group_instances(valid, shrunk, count=4, cell=8)
    votes = centre_votes(shrunk)
    alternatives, ok, image = split_alternatives(candidates, found, votes, torch.tensor([True]), min_part=10)
    assert image.tolist() == [0, 0] and ok.sum(1).tolist() == [3, 3]  # both candidates split, each gives 3 candidates
    for alternative in alternatives:
        assert (
            torch.equal(alternative.any(0), candidates[0].any(0)) and not (alternative.sum(0) > 1).any()
        )  # the same pixels, parted
    assert (
        len(split_alternatives(candidates, found, votes, torch.tensor([True]), min_part=70)[2]) == 1
    )  # the square's halves are too small
    assert (
        len(split_alternatives(candidates, found, votes, torch.tensor([False]), min_part=10)[2]) == 0
    )  # an image not asked for
    full = torch.ones_like(found)
    assert (
        len(split_alternatives(candidates, full, votes, torch.tensor([True]), min_part=10)[2]) == 0
    )  # no empty row to put a part in


def test_assignment_score_sums_the_chosen_pairs_log_probabilities():
    logits = torch.tensor([[[0.0, 0.0, 5.0], [9.0, 0.0, 0.0], [3.0, 0.0, 2.0]]])
    valid = torch.tensor([[True, False, True]])
    extra = torch.tensor([[[0.5, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, -1.0]]])
    index, found = assign_slots(logits, valid, slots=3, extra=extra)
    log_p = logits.log_softmax(-1) + extra
    expected = sum(float(log_p[0, index[0, n], n]) for n in range(3) if found[0, n])
    assert float(assignment_score(logits, index, found, extra)[0]) == pytest.approx(expected)
    assert float(assignment_score(logits, index, torch.zeros_like(found))[0]) == 0.0
