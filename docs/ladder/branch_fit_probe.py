"""Probe: do the crop branches fit their training objects better than held-out ones (row B6, docs/training.md)?

For each checkpoint, :func:`caret.branch_training.measure_branches` on the objects (``visib_fract >= 0.1``) of the
first 200 frames of the training split and of val_known, at the true masks and at their own matched candidates
(:func:`caret.branch_training.own_candidates`). One JSON line per checkpoint and split. Research script:

    python docs/ladder/branch_fit_probe.py data/caret runs/B5/last.pt runs/B6/last.pt
"""

import json
import sys

import torch

from caret.branch_training import measure_branches, own_candidates
from caret.evaluate import load_model
from caret.ladder import load_objects

data = sys.argv[1]
for checkpoint in sys.argv[2:]:
    model, _, _ = load_model(checkpoint, torch.device("cpu"))
    model.to(memory_format=torch.channels_last)
    for split in ("train", "val_known"):
        objects = load_objects(data, split, 200, 0.1)
        own, matched = own_candidates(model, objects)
        row = {"checkpoint": checkpoint, "split": split, "objects": len(objects), "true": measure_branches(model, objects),
               "own": measure_branches(model, own, matched.nonzero()[:, 0])}  # fmt: skip
        print(json.dumps(row), flush=True)
