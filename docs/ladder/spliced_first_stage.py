"""Evaluate one model's pose branches under another model's first stage (rows F8a / F8b of docs/training.md).

--checkpoint gives everything but the first stage; --first-stage-from gives the backbone and the segmentation,
offset, z-map and heatmap heads. Both are read as ``evaluate`` reads them (bf16 exports included); the report is
``evaluate``'s, on the named splits, written to --out. Research script, kept as it ran:

    python docs/ladder/spliced_first_stage.py --checkpoint data/checkpoints/caret_cpu.pt --first-stage-from R.pt \
        --data data/caret --splits val_known test_known test --out R.json
"""

import argparse

import torch

from caret.evaluate import evaluate_splits, format_report, load_model, write_report

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--first-stage-from", required=True)
p.add_argument("--data", required=True)
p.add_argument("--splits", nargs="+", default=["val_known"])
p.add_argument("--out", required=True)
args = p.parse_args()

model, config, state = load_model(args.checkpoint, torch.device("cpu"))
other = load_model(args.first_stage_from, torch.device("cpu"))[0]
for name in ("backbone", "seg_head", "offset_head", "z_head", "heat_head"):
    getattr(model, name).load_state_dict(getattr(other, name).state_dict())
summaries, _ = evaluate_splits(model, config, args.data, args.splits)
report = {"checkpoint": args.checkpoint, "first_stage_from": args.first_stage_from, "epoch": state["epoch"], "config": config.to_json(), "splits": summaries}
write_report(report, args.out)
print(format_report(report))
