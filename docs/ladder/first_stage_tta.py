"""Probe (docs/training.md, row B12's diagnosis): the first stage's foreground logits and centre offsets averaged over
the image and a flipped or rotated copy at inference, so the candidates come from the average; everything else as
shipped. ``TTA=hflip`` (mirrored left-right) or ``TTA=rot180`` (turned half a turn); the rest of the line is
``python -m caret``'s. Research script, kept as it ran:

    TTA=hflip python docs/ladder/first_stage_tta.py evaluate --checkpoint data/checkpoints/caret_cpu.pt --data data/caret --splits val_known
"""

import os
import sys

import torch

import caret.models
from caret.cli import main

FLIPS = {"hflip": (-1,), "rot180": (-2, -1)}[os.environ["TTA"]]  # the image axes flipped
plain_first_stage = caret.models.CaRET.first_stage


def averaged_first_stage(self, images):
    features, out = plain_first_stage(self, images)
    if self.training:
        return features, out
    other = plain_first_stage(self, images.flip(FLIPS))[1]
    offsets = other["offsets"].flip(FLIPS).clone()
    for dim in FLIPS:  # a flip of the u axis (-1) negates du, of the v axis (-2) dv
        offsets[:, 0 if dim == -1 else 1] *= -1
    out = dict(out, seg_logits=(out["seg_logits"] + other["seg_logits"].flip(FLIPS)) / 2, offsets=(out["offsets"] + offsets) / 2)
    return features, out


caret.models.CaRET.first_stage = averaged_first_stage
torch.set_grad_enabled(False)
sys.exit(main(sys.argv[1:]))
