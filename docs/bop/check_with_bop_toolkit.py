"""Read a caret dataset with bop_toolkit's own loaders and check its annotations against BOP's definitions.

bop_toolkit is not a caret dependency (it is not on PyPI); put a checkout on the path first::

    git clone https://github.com/thodan/bop_toolkit /tmp/bop_toolkit
    pip install imageio pypng scipy
    PYTHONPATH=/tmp/bop_toolkit python docs/bop/check_with_bop_toolkit.py --data DIR --split test --scene 0

Checks, for every annotated object of one scene: ``bbox_visib`` is ``misc.calc_2d_bbox`` of ``mask_visib``,
``px_count_valid`` the amodal ``mask/`` pixels with a valid depth, ``px_count_visib`` the ``mask_visib``
pixels; and that ``camera.json``, the PLYs (with normals) and the continuous symmetries load.
"""

import argparse

import numpy as np
from bop_toolkit_lib import inout, misc

p = argparse.ArgumentParser()
p.add_argument("--data", required=True)
p.add_argument("--split", default="test")
p.add_argument("--scene", type=int, default=0)
args = p.parse_args()
root, scene = args.data, f"{args.data}/{args.split}/{args.scene:06d}"

camera = inout.load_cam_params(f"{root}/camera.json")
print("camera.json:", camera["im_size"], camera["K"].ravel().tolist(), "depth_scale", camera["depth_scale"])
models = inout.load_json(f"{root}/models/models_info.json", keys_to_int=True)
model = inout.load_ply(f"{root}/models/obj_000001.ply")
print("obj_000001.ply:", model["pts"].shape[0], "vertices, normals", model["normals"].shape)
symmetric = [k for k, v in models.items() if "symmetries_continuous" in v]
print(f"obj {symmetric[0]}: {len(misc.get_symmetry_transformations(models[symmetric[0]], 0.01))} symmetry transformations")

gt = inout.load_scene_gt(f"{scene}/scene_gt.json")
cameras = inout.load_scene_camera(f"{scene}/scene_camera.json")
info = inout.load_json(f"{scene}/scene_gt_info.json", keys_to_int=True)
checked = 0
for im, objects in gt.items():
    depth = inout.load_depth(f"{scene}/depth/{im:06d}.png") * cameras[im]["depth_scale"]
    for g, _ in enumerate(objects):
        record = info[im][g]
        visible = inout.load_im(f"{scene}/mask_visib/{im:06d}_{g:06d}.png") > 0
        amodal = inout.load_im(f"{scene}/mask/{im:06d}_{g:06d}.png") > 0
        if visible.any():
            ys, xs = visible.nonzero()
            assert misc.calc_2d_bbox(xs, ys, camera["im_size"]) == record["bbox_visib"], (im, g)
        assert int(np.sum(depth[amodal] > 0)) == record["px_count_valid"], (im, g)
        assert int(visible.sum()) == record["px_count_visib"], (im, g)
        assert record["px_count_visib"] <= record["px_count_valid"] <= record["px_count_all"], (im, g)
        checked += 1
print(f"{checked} objects of {len(gt)} images agree with BOP's definitions")
