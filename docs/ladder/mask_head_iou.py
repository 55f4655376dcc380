"""A mask head scored against the true masks, at the true masks and at the model's own candidates (row R10).

`train-branches` logged the head's IoU at the own candidates against those candidates' masks until this was fixed
(``measure_branches(..., true_owners=...)``); this script measures it again from a finished run. Research script,
kept as it ran:

    python docs/ladder/mask_head_iou.py --checkpoint runs/R10/last.pt --data data/caret --split val_known
"""

import argparse
import json

import torch

from caret.branch_training import measure_branches, own_candidates
from caret.evaluate import load_model
from caret.ladder import load_objects

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", required=True)
p.add_argument("--split", default="val_known")
args = p.parse_args()

torch.set_grad_enabled(False)
model, _, _ = load_model(args.checkpoint, torch.device("cpu"))
objects = load_objects(args.data, args.split, 10**9, 0.1)
own, matched = own_candidates(model, objects)
for name, rows in (("true masks", measure_branches(model, objects)),
                   ("own candidates", measure_branches(model, own, matched.nonzero()[:, 0], true_owners=objects.owners))):
    print(name, json.dumps({c: {k: v[k] for k in ("mask_iou", "cut_mask_iou")} for c, v in rows.items()}))
