"""caret.decode on synthetic network outputs with known answers."""

import pytest
import torch

from caret.dataset import TargetSizes, dense_targets
from caret.decode import (
    blend_depth,
    boxes_from_masks,
    category_masks,
    compose_pose,
    decode,
    heatmap_peaks,
    mean_depth,
    scale_boxes,
)
from caret.geometry import intrinsics_matrix, invert_transform, make_transform, project
from caret.rotations import random_rotations

K = torch.tensor([[280.0, 0, 127.5], [0, 280.0, 127.5], [0, 0, 1]])


def logits_from_labels(labels, n):
    return torch.nn.functional.one_hot(labels, n + 1).permute(0, 3, 1, 2).float() * 10


def test_masks_are_opened_and_boxed():
    labels = torch.zeros(1, 32, 32, dtype=torch.long)
    labels[0, 5:12, 8:20] = 2  # a block of category 2 (class channel 2 -> mask index 1)
    labels[0, 25, 25] = 1  # one stray pixel of category 1
    masks = category_masks(logits_from_labels(labels, 3))
    assert masks.shape == (1, 3, 32, 32)
    assert not masks[0, 0].any()  # the speckle is gone
    assert masks[0, 1].sum() == 7 * 12  # the block survives the opening intact
    boxes, found = boxes_from_masks(masks)
    assert found.tolist() == [[False, True, False]]
    assert boxes[0, 1].tolist() == [8, 5, 19, 11]
    assert boxes[0, 0].tolist() == [0, 0, 31, 31]  # empty: the whole image
    # a 32-pixel box covering columns 8..19 covers image columns 64..159 at 8x
    assert scale_boxes(boxes[0, 1], 8.0).tolist() == [64, 40, 159, 95]


def test_heatmap_peak_lands_on_the_projected_origin():
    # choose an origin whose projection is the centre of heatmap pixel (row 10, col 20) at 8x: u = 8*20+3.5
    z = 0.6
    u, v = 8 * 20 + 3.5, 8 * 10 + 3.5
    origin = torch.tensor([[[(u - 127.5) / 280 * z, (v - 127.5) / 280 * z, z]]])
    mask = torch.full((1, 256, 256), -1)
    t = dense_targets(mask, torch.tensor([[1]]), origin, K[None], num_categories=1, sizes=TargetSizes())
    logit = torch.logit(t["heatmap"].clamp(1e-4, 1 - 1e-4))
    pixels, score = heatmap_peaks(logit, (256, 256))
    assert abs(pixels[0, 0, 0] - u) <= 0.5 and abs(pixels[0, 0, 1] - v) <= 0.5
    assert score[0, 0] > 0.99


def test_mean_depth_over_the_mask_and_fallback():
    zmap = torch.rand(1, 2, 64, 64) * 5
    zmap[0, 0, 10:20, 10:20] = 0.7
    masks = torch.zeros(1, 2, 128, 128, dtype=torch.bool)
    masks[0, 0, 20:40, 20:40] = True  # the same region at twice the resolution
    depth = mean_depth(zmap, masks)
    assert depth[0, 0] == pytest.approx(0.7)
    assert depth[0, 1] == pytest.approx(zmap[0, 1].mean().item())  # empty mask: the whole map


def test_compose_pose():
    R = random_rotations(3, generator=0)
    t = torch.randn(3, 3)
    T_canon_obj = make_transform(random_rotations(3, generator=1), torch.randn(3, 3))
    T = compose_pose(R, t, T_canon_obj)
    torch.testing.assert_close(T @ invert_transform(T_canon_obj), make_transform(R, t))


def test_decode_recovers_a_known_scene():
    """Outputs made from the ground truth decode back to the ground-truth poses."""
    z = torch.tensor([0.55, 0.8])
    uv = torch.tensor([[8 * 12 + 3.5, 8 * 9 + 3.5], [8 * 25 + 3.5, 8 * 22 + 3.5]])
    origins = torch.stack(((uv[:, 0] - 127.5) / 280 * z, (uv[:, 1] - 127.5) / 280 * z, z), -1)[None]
    mask = torch.full((1, 256, 256), -1)
    mask[0, 60:100, 80:120] = 0
    mask[0, 170:200, 190:230] = 1
    categories = torch.tensor([[1, 2]])
    t = dense_targets(mask, categories, origins, K[None], num_categories=2)
    R_cam_canon = random_rotations((1, 2), generator=3)
    T_canon_obj = make_transform(random_rotations((1, 2), generator=4), torch.tensor([0.01, -0.02, 0.03]))
    outputs = {
        "seg_logits": logits_from_labels(t["seg"], 2),
        "zmap": t["zmap"] + (~t["zmask"]) * 3.0,  # garbage outside the masks must not matter
        "heatmap_logits": torch.logit(t["heatmap"].clamp(1e-4, 1 - 1e-4)),
        "R_cam_canon": R_cam_canon,
        "T_canon_obj": T_canon_obj,
    }
    d = decode(outputs, K[None], (256, 256))
    assert d["found"].all()
    torch.testing.assert_close(d["depth"], z[None])
    # pixels within half a pixel in u and v -> translations within sqrt(2) / 2 px * z / f
    bound = 0.71 * z / 280 + 1e-5
    assert ((d["t_cam_canon"] - origins).norm(dim=-1)[0] <= bound).all()
    expected = make_transform(R_cam_canon, origins) @ T_canon_obj
    torch.testing.assert_close(d["T_cam_obj"][..., :3, :3], expected[..., :3, :3])
    assert ((d["T_cam_obj"][..., :3, 3] - expected[..., :3, 3]).norm(dim=-1)[0] <= bound).all()
    # boxes in image pixels enclose the masks
    x0, y0, x1, y1 = d["boxes"][0, 0].tolist()
    assert x0 <= 80 and y0 <= 60 and x1 >= 119 and y1 >= 99 and x1 - x0 < 44


def test_blend_depth_keeps_the_pixel_and_mixes_the_depths_geometrically():
    """blend_depth moves a point along its own ray: it projects where it did, at exp((1 - w) log z + w log z')."""
    K = intrinsics_matrix(300.0, 300.0, 128.0, 128.0, dtype=torch.float64)
    t = torch.tensor([[0.1, -0.05, 0.8], [-0.2, 0.1, 1.2]], dtype=torch.float64)
    other = torch.tensor([1.0, 0.6], dtype=torch.float64)
    assert torch.equal(blend_depth(t, other, 0.0), t)
    for w in (0.25, 0.75, 1.0):
        moved = blend_depth(t, other, w)
        assert torch.allclose(moved[:, 2], t[:, 2] ** (1 - w) * other**w)
        assert torch.allclose(project(moved[:, None], K)[:, 0], project(t[:, None], K)[:, 0])
