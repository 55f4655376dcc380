"""caret.crops: the virtual crop camera, allocentric rotations, and dense object-coordinate targets."""

import math

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from caret.crop_rotation import crop_mask_target
from caret.crops import (
    boxes_to_centres,
    camera_to_crop,
    crop_camera,
    crop_images,
    crop_pixels,
    crop_to_camera,
    decode_translation,
    encode_translation,
    image_to_crop,
    jitter_boxes,
    object_coordinates,
    object_extent,
    paste_crop_maps,
    ray_to_axis,
    roll,
    sample_at,
    sample_frames,
)
from caret.dataset import FrameStore
from caret.geometry import apply_transform, intrinsics_matrix, project
from caret.rotations import random_rotations
from tests.helpers import small_dataset

K = intrinsics_matrix(280.0, 280.0, 127.5, 127.5, dtype=torch.float64)


def random_setup(n: int, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    centre = torch.rand(n, 2, generator=gen, dtype=torch.float64) * 256
    side = 20 + torch.rand(n, generator=gen, dtype=torch.float64) * 80
    theta = (torch.rand(n, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi
    return centre, side, theta, K.expand(n, 3, 3)


def test_ray_to_axis_takes_the_ray_to_the_optical_axis():
    centre, _, _, Ks = random_setup(64)
    R = ray_to_axis(centre, Ks)
    ray = torch.cat(((centre - 127.5) / 280.0, torch.ones(64, 1, dtype=torch.float64)), -1)
    ray = ray / ray.norm(dim=-1, keepdim=True)
    assert torch.allclose(
        (R @ ray[..., None])[..., 0], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(64, 3), atol=1e-12
    )
    assert torch.allclose(R.transpose(-1, -2) @ R, torch.eye(3, dtype=torch.float64).expand(64, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(64, dtype=torch.float64))
    assert torch.allclose(
        ray_to_axis(torch.tensor([127.5, 127.5], dtype=torch.float64), K), torch.eye(3, dtype=torch.float64)
    )


def test_crop_translation_round_trips_and_is_scale_invariant():
    centre, side, theta, Ks = random_setup(128)
    R_crop_cam, K_crop = crop_camera(centre, side, Ks, 64, theta)
    gen = torch.Generator().manual_seed(3)
    t = torch.cat(
        (
            torch.randn(128, 2, generator=gen, dtype=torch.float64) * 0.1,
            0.4 + torch.rand(128, 1, generator=gen, dtype=torch.float64),
        ),
        -1,
    )
    extent = 0.05 + torch.rand(128, generator=gen, dtype=torch.float64) * 0.2
    code = encode_translation(t, R_crop_cam, K_crop, extent, 64)
    assert torch.allclose(decode_translation(code, R_crop_cam, K_crop, extent, 64), t, atol=1e-12)
    # a point on the crop's axis sits at the centre; twice as far, twice as big an object: the same code
    on_axis = R_crop_cam.transpose(-1, -2) @ torch.tensor([0.0, 0.0, 0.7], dtype=torch.float64)[:, None]
    assert torch.allclose(
        encode_translation(on_axis[..., 0], R_crop_cam, K_crop, extent, 64)[:, :2],
        torch.zeros(128, 2, dtype=torch.float64),
        atol=1e-12,
    )
    assert torch.allclose(encode_translation(2 * t, R_crop_cam, K_crop, 2 * extent, 64), code, atol=1e-12)
    # the offset is where the point projects in the crop, in units of the crop's side
    uv = project(((R_crop_cam @ t[..., None])[..., 0])[:, None], K_crop)[:, 0]
    assert torch.allclose(code[:, :2], (uv - 31.5) / 64, atol=1e-12)


def test_object_extent_ignores_rotation_and_translation():
    points = torch.randn(5, 100, 3, dtype=torch.float64) * torch.tensor([0.1, 0.05, 0.02], dtype=torch.float64)
    R = random_rotations(5, generator=2, dtype=torch.float64)
    moved = points @ R.transpose(-1, -2) + torch.tensor([0.3, -0.2, 0.9], dtype=torch.float64)
    assert torch.allclose(object_extent(moved), object_extent(points), atol=1e-12)
    assert torch.allclose(object_extent(2 * points), 2 * object_extent(points), atol=1e-12)


def test_allocentric_rotation_round_trips_exactly():
    centre, side, theta, Ks = random_setup(128)
    R_crop_cam, _ = crop_camera(centre, side, Ks, 64, theta)
    R_cam_obj = random_rotations(128, generator=1, dtype=torch.float64)
    R_crop_obj = camera_to_crop(R_cam_obj, R_crop_cam)
    assert torch.allclose(crop_to_camera(R_crop_obj, R_crop_cam), R_cam_obj, atol=1e-13)
    assert not torch.allclose(R_crop_obj, R_cam_obj, atol=1e-3)


def test_the_crop_shows_points_where_its_camera_projects_them():
    """A point that the crop camera projects onto crop pixel (i, j) is seen there: crop_pixels maps that crop
    pixel to the point's projection in the real image."""
    n, S = 32, 64
    centre, side, theta, Ks = random_setup(n, seed=2)
    R_crop_cam, K_crop = crop_camera(centre, side, Ks, S, theta)
    gen = torch.Generator().manual_seed(3)
    ij = torch.randint(0, S, (n, 2), generator=gen)
    depth = 0.3 + torch.rand(n, generator=gen, dtype=torch.float64)
    ray_crop = torch.cat(
        ((ij.flip(-1) - (S - 1) / 2) / K_crop[:, 0, 0, None], torch.ones(n, 1, dtype=torch.float64)), -1
    )
    x_cam = (R_crop_cam.transpose(-1, -2) @ (ray_crop * depth[:, None])[..., None])[..., 0]
    seen = project(x_cam[:, None], Ks)[:, 0]
    looked = crop_pixels(R_crop_cam, K_crop, Ks, S)[torch.arange(n), ij[:, 0], ij[:, 1]]
    assert torch.allclose(seen, looked, atol=1e-9)
    # and the crop camera sees the crop centre's ray on its optical axis
    centre_ray = torch.cat(((centre - 127.5) / 280.0, torch.ones(n, 1, dtype=torch.float64)), -1)
    on_axis = (R_crop_cam @ centre_ray[..., None])[..., 0]
    assert torch.allclose(on_axis[:, :2], torch.zeros(n, 2, dtype=torch.float64), atol=1e-12)


def test_roll_turns_the_crop_image():
    """Rolling the crop camera by 90 degrees turns the crop by 90 degrees (no roll at the principal point)."""
    image = torch.rand(1, 3, 256, 256, generator=torch.Generator().manual_seed(4), dtype=torch.float64)
    centre = torch.tensor([[127.5, 127.5]], dtype=torch.float64)
    side = torch.tensor([64.0], dtype=torch.float64)
    plain = crop_images(image, *crop_camera(centre, side, K[None], 64), K[None], 64)
    turned = crop_images(
        image, *crop_camera(centre, side, K[None], 64, torch.tensor([math.pi / 2], dtype=torch.float64)), K[None], 64
    )
    # the crop shows the image turned by -theta: its pixel (i, j) is the plain crop's (j, S-1-i)
    assert torch.allclose(turned[0], plain[0].transpose(-1, -2).flip(-2), atol=1e-9)
    assert torch.allclose(roll(torch.tensor(math.pi / 2, dtype=torch.float64)) @ torch.tensor([1.0, 0, 0], dtype=torch.float64),
                          torch.tensor([0.0, 1, 0], dtype=torch.float64), atol=1e-12)  # fmt: skip


def test_sample_frames_agrees_with_grid_sample():
    gen = torch.Generator().manual_seed(6)
    bank = torch.randint(0, 256, (5, 40, 50, 3), generator=gen, dtype=torch.uint8)
    frame = torch.tensor([4, 0, 2])
    pixels = (
        torch.rand(3, 7, 9, 2, generator=gen, dtype=torch.float64) * torch.tensor([60.0, 50.0], dtype=torch.float64) - 5
    )
    expected = sample_at(bank[frame].permute(0, 3, 1, 2).double(), pixels)
    assert torch.allclose(sample_frames(bank, frame, pixels).double(), expected, atol=1e-3)
    nearest = sample_frames(bank, frame, pixels, mode="nearest")
    assert nearest.dtype == torch.uint8 and torch.equal(
        nearest.double(), sample_at(bank[frame].permute(0, 3, 1, 2).double(), pixels.round(), mode="nearest")
    )


def test_boxes_and_jitter():
    centre, side = boxes_to_centres(torch.tensor([[10.0, 20.0, 29.0, 59.0]]))
    assert centre.tolist() == [[19.5, 39.5]] and side.tolist() == [40.0]
    gen = torch.Generator().manual_seed(0)
    c, s = jitter_boxes(centre.expand(1000, 2), side.expand(1000), gen)
    assert ((c - centre).abs() <= 0.25 * 40 + 1e-6).all() and ((s >= 30 - 1e-6) & (s <= 50 + 1e-6)).all()
    assert (c - centre).abs().max() > 8 and s.min() < 32 and s.max() > 48


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    return small_dataset(tmp_path_factory.mktemp("crops"), frames=3, seed=11)


def test_object_coordinates_lie_on_the_posed_model(rendered):
    """The dense target of a rendered frame: every coordinate lies on the instance's mesh within 2 mm."""
    store = FrameStore(rendered, "train")
    checked = 0
    for index in range(len(store)):
        depth = torch.from_numpy(store.depth(index))[None]
        owners = torch.from_numpy(store.instance_mask(index))
        Kf = torch.from_numpy(store.K(index))[None]
        for gt, a in enumerate(store.annotations(index)):
            if a.visib_fract < 0.3:
                continue
            x, y, w, h = a.bbox_visib
            centre, side = boxes_to_centres(torch.tensor([[x, y, x + w, y + h]], dtype=torch.float64))
            T = torch.from_numpy(a.T_cam_obj)[None]
            R_crop_cam, K_crop = crop_camera(centre, side * 1.5, Kf, 32)
            coords, mask = object_coordinates(depth, (owners == gt)[None], T, R_crop_cam, K_crop, Kf, 32)
            assert mask.sum() > 20
            points = coords[0].permute(1, 2, 0)[mask[0]].numpy()
            model = store.models[a.obj_id]
            mesh = trimesh.load(rendered / "models" / f"obj_{a.obj_id:06d}.ply")  # millimetres
            surface, _ = trimesh.sample.sample_surface(mesh, 200_000, seed=0)  # < 1 mm apart
            distance, _ = cKDTree(surface).query(points * 1000.0)
            assert np.percentile(distance, 95) < 2.0, (model.instance_id, np.percentile(distance, [50, 95]))
            # and back in the camera they project inside the object's visible box
            uv = project(apply_transform(T, torch.from_numpy(points)[None]), Kf)[0]
            assert ((uv[:, 0] > x - 1) & (uv[:, 0] < x + w + 1) & (uv[:, 1] > y - 1) & (uv[:, 1] < y + h + 1)).all()
            checked += 1
    assert checked >= 4


def test_make_crops_centre_on_the_box_in_both_modes():
    """The crop's centre pixel looks at the box centre, allocentric or affine, rolled or not."""
    from caret.crop_rotation import CropRotationConfig, make_crops

    n = 8
    gen = torch.Generator().manual_seed(5)
    boxes = (
        torch.tensor([[40.0, 60.0, 79.0, 89.0]], dtype=torch.float64).expand(n, 4)
        + torch.rand(n, 1, generator=gen, dtype=torch.float64) * 120
    )
    centre, _ = boxes_to_centres(boxes)
    rows = torch.arange(256, dtype=torch.float64)
    # channel 0 holds u, channel 1 holds v (a float bank: make_crops keeps its values): a crop shows where it looks
    images = torch.stack(
        (rows[None, :].expand(256, 256), rows[:, None].expand(256, 256), torch.zeros(256, 256, dtype=torch.float64)), -1
    )[None]
    owners = torch.zeros(1, 256, 256, dtype=torch.int8)
    frame, gt = torch.zeros(n, dtype=torch.long), torch.zeros(n, dtype=torch.long)
    for allocentric in (True, False):
        config = CropRotationConfig(crop_size=16, masked=False, allocentric=allocentric, jitter=False, inplane_deg=90.0)
        for generator in (None, torch.Generator().manual_seed(1)):
            crops, R_crop_cam, _ = make_crops(images, owners, frame, gt, boxes, K.expand(n, 3, 3), config, generator)
            looked = crops[:, :2, 7:9, 7:9].mean((-1, -2))  # the four pixels around the crop's centre
            assert torch.allclose(looked, centre, atol=0.05), (allocentric, generator, looked - centre)
            assert torch.allclose(
                R_crop_cam @ R_crop_cam.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(n, 3, 3), atol=1e-12
            )


def test_a_crop_mask_pasted_back_lies_on_the_object_it_was_cut_from():
    """The true mask cut into a rolled, off-centre crop (:func:`crop_mask_target`) and read back into the image
    (:func:`paste_crop_maps`) covers the object's pixels the crop sees and nothing else; where the crop runs past
    the image the target is empty, though annotation 0 is the one cut (sample_frames reads 0 outside a frame)."""
    H = W = 96
    owners = torch.full((1, H, W), -1, dtype=torch.int8)
    owners[0, 10:40, 4:30] = 0  # annotation 0 near the left edge
    owners[0, 50:80, 40:90] = 1
    K = intrinsics_matrix(120.0, 120.0, (W - 1) / 2, (H - 1) / 2, dtype=torch.float64)[None].expand(2, 3, 3)
    centre = torch.tensor([[16.5, 24.5], [64.5, 64.5]], dtype=torch.float64)
    R_crop_cam, K_crop = crop_camera(
        centre, torch.tensor([56.0, 64.0], dtype=torch.float64), K, 32, torch.tensor([0.7, -2.0], dtype=torch.float64)
    )

    pixels = crop_pixels(R_crop_cam, K_crop, K, 32).reshape(2, -1, 2)
    back, ahead = image_to_crop(pixels, R_crop_cam, K_crop, K)  # the inverse of crop_pixels
    v, u = torch.meshgrid(torch.arange(32.0), torch.arange(32.0), indexing="ij")
    torch.testing.assert_close(back, torch.stack((u, v), -1).reshape(1, -1, 2).double().expand(2, -1, -1))
    assert bool(ahead.all())

    target = crop_mask_target(
        owners, torch.tensor([0, 0]), torch.tensor([0, 1]), R_crop_cam, K_crop, K, 32
    )  # (2, 8, 8)
    outside = (
        (crop_pixels(R_crop_cam, K_crop, K, 32)[0, ..., 0] < -0.5).reshape(8, 4, 8, 4).all(3).all(1)
    )  # cells wholly left of the image
    assert bool(outside.any()) and float(target[0][outside].abs().max()) == 0.0
    assert 0.1 < float(target[0].mean()) < 0.9 and 0.1 < float(target[1].mean()) < 0.9

    pasted, inside = paste_crop_maps(target.double(), R_crop_cam, K_crop, K, 32, (H, W), (H // 2, W // 2))
    truth = torch.stack([(owners[0] == a) for a in (0, 1)]).reshape(2, H // 2, 2, W // 2, 2).float().mean((2, 4)) > 0.5
    for a in (0, 1):
        seen = inside[a]
        agree = ((pasted[a] > 0.5) == truth[a])[seen].double().mean()
        assert float(agree) > 0.93, (a, float(agree))
    ones, inside = paste_crop_maps(
        torch.ones(2, 8, 8, dtype=torch.float64), R_crop_cam, K_crop, K, 32, (H, W), (H // 2, W // 2)
    )
    assert bool(inside.any())
    torch.testing.assert_close(
        ones, inside.double(), atol=1e-6, rtol=0
    )  # a crop's edge cells reach its border undiluted
