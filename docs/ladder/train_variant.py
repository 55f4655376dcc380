"""Train a preset with some of its TrainConfig fields changed: one ladder row (resumable).

    python docs/ladder/train_variant.py --data data/caret --preset cpu --set crop_masks='"matched"' --out runs/F3 [--resume]

Each ``--set field=value`` takes a JSON value (strings in double quotes). The run is an ordinary
:func:`caret.train.train` run: a checkpoint every epoch, ``--resume`` continues it exactly, and
``python -m caret evaluate`` reads its ``last.pt``. Research script; see docs/training.md, rows F.
"""

import argparse
import dataclasses
import json

from caret.train import PRESETS, train

p = argparse.ArgumentParser()
p.add_argument("--data", required=True)
p.add_argument("--preset", default="cpu", choices=sorted(PRESETS))
p.add_argument("--set", action="append", default=[], metavar="FIELD=JSON", help="a TrainConfig field and its value")
p.add_argument("--out", required=True)
p.add_argument("--resume", action="store_true")
args = p.parse_args()

changes = {}
for item in args.set:
    field, _, value = item.partition("=")
    changes[field] = json.loads(value)
config = dataclasses.replace(PRESETS[args.preset], **changes)
print(f"{args.preset} with {changes}: {args.out}", flush=True)
for row in train(args.data, args.out, config, resume=args.resume, progress=False):
    pass
