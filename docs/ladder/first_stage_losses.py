"""The first stage's training losses of several checkpoints on the same frames and the same augmentation
(docs/training.md, row R3). A run's log averages each epoch over other frames while the weights move, so two runs'
logs cannot say which first stage fits better; this reads each checkpoint's first stage in training mode (batch
statistics, as the log's) on the first ``--frames`` frames of a split, with the generator of batch ``i`` seeded
``i``, without a step. Research script:

    python docs/ladder/first_stage_losses.py --data data/caret runs/P1/last.pt runs/Q0/last.pt runs/R1/last.pt runs/R3/last.pt
"""

import argparse
import json

import torch

from caret.dataset import PoseDataset
from caret.models import CaRET
from caret.train import TrainConfig, load_checkpoint, training_step

p = argparse.ArgumentParser()
p.add_argument("checkpoints", nargs="+", help="training checkpoints (last.pt of train or train-branches)")
p.add_argument("--data", default="data/caret")
p.add_argument("--split", default="train")
p.add_argument("--frames", type=int, default=64)
args = p.parse_args()

data = PoseDataset(args.data, args.split)
batches = list(torch.utils.data.DataLoader(torch.utils.data.Subset(data, range(min(args.frames, len(data)))), batch_size=16))
for path in args.checkpoints:
    state = load_checkpoint(path)
    record = json.loads(state["config"]) if isinstance(state["config"], str) else state["config"]
    config = TrainConfig.from_json(record)
    model = CaRET(config.model)
    model.load_state_dict(state["model"])
    model.train()
    mean = dict.fromkeys(("seg", "offset", "heat", "z"), 0.0)
    with torch.no_grad():
        for i, batch in enumerate(batches):
            terms = training_step(model, batch, config, torch.Generator().manual_seed(i), first_stage_only=True).terms
            for key in mean:
                mean[key] += float(terms[key]) / len(batches)
    print(path, ", ".join(f"{key} {value:.4f}" for key, value in mean.items()), flush=True)
