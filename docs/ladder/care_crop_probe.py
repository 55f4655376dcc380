"""Research probe of docs/training.md (rows C): CaRE with CaRET's crop branch on notebook 06's data.

The notebook's datasets (``--frames scattered``: section 5's) (seed 0, the ``cpu`` preset of :data:`caret.care.PRESETS`, rendered into
``caret.data_dir()/care`` by the notebook or by this script), one CaRE run of 15 epochs on one core, its
validation log and its figures on the unknown test drills in the same views.

    python docs/ladder/care_crop_probe.py --views so3 --out runs/care_crop_so3.json            # anchors, all of SO(3)
    python docs/ladder/care_crop_probe.py --views so3 --bins 0 --out runs/care_crop_so3_6d.json  # the same, 6D regression
    python docs/ladder/care_crop_probe.py --views cap --out runs/care_crop_cap.json             # anchors, the 90-degree cap
    python docs/ladder/care_crop_probe.py --views cap --frames scattered --beta 0 --out runs/care_crop_cap_scattered_b0.json
    python docs/ladder/care_crop_probe.py --views cap --frames scattered --no-signature --out runs/care_crop_cap_scattered_nosig.json
"""

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import caret  # noqa: E402
from caret import care  # noqa: E402
from caret.models import parameter_count  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--views", choices=("cap", "so3"), default="so3", help="the 90-degree cap, or all of SO(3) (with in-plane turns)")
p.add_argument("--bins", type=int, default=None, help="anchors of the crop branch (default: the preset's, 512; 0: 6D regression)")
p.add_argument("--beta", type=float, default=0.5)
p.add_argument("--no-signature", action="store_true", help="the branch's head without the point signature (crop_signature=False)")
p.add_argument("--frames", choices=("prealigned", "scattered"), default="prealigned", help="the drills' authoring frames")
p.add_argument("--out", required=True)
args = p.parse_args()
torch.set_num_threads(1)
preset = care.PRESETS["cpu"]
n_train, n_val, n_test = preset.frames
catalog = dict(catalog_seed=0, n_train=5, n_val=2, n_test=preset.n_test)


def data(split, count, seed):
    views = {"max_angle_deg": None if args.views == "so3" else 90.0, "frames": args.frames}
    config = care.CareDataConfig(split=split, count=count, seed=seed, size=preset.size, focal=140.0 * preset.size / 128,
                                 **catalog, **views)  # fmt: skip
    return care.build_care_dataset(config, caret.data_dir() / "care")


train, val = data("train", n_train, 0), data("train", n_val, 1)
crop = preset.crop if args.bins is None else dataclasses.replace(preset.crop, bins=args.bins)
config = dataclasses.replace(preset.with_crop_branch(beta=args.beta, inplane_deg=180.0 if args.views == "so3" else 0.0),
                             model=dataclasses.replace(preset.with_crop_branch().model, crop=crop,
                                                       crop_signature=not args.no_signature))  # fmt: skip
began = time.perf_counter()
model, log = care.train_care(config, train, val)
result = {"args": vars(args), "seconds": time.perf_counter() - began, "parameters": parameter_count(model), "log": log}
for row in log:
    print(f"epoch {row['epoch']:2d}: val median {row['val_median_deg']:6.1f} deg, ADD<0.1d {100 * row['val_add_accuracy']:5.1f}%")
e = care.evaluate_rotations(model, data("test", n_test, 2))
result |= {"test_median_deg": e["median_deg"], "test_add_pct": 100 * e["add_accuracy"]}
print(f"unknown drills: median {e['median_deg']:.1f} deg, ADD<0.1d {100 * e['add_accuracy']:.1f}%")
Path(args.out).parent.mkdir(parents=True, exist_ok=True)
Path(args.out).write_text(json.dumps(result, indent=1, default=float))
print(f"{result['seconds']:.0f} s of training, {result['parameters']} parameters -> {args.out}")
