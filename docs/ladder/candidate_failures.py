"""How a foreground CaRET's candidates fail the objects they miss (docs/training.md, row B12's diagnosis).

For each annotated object of the first --frames frames, its best-overlapping candidate (a linear assignment on the
IoU, as ``candidate_diagnosis.py``'s "oracle naming") and where the object's other pixels went: into a candidate
that another object took (a merge or a neighbour's overreach), into a candidate no object took (a fragment), or
outside the predicted foreground. Prints the shares pooled over all objects' pixels, then one line per object whose
best candidate has IoU < 0.5. Research script, kept as it ran:

    python docs/ladder/candidate_failures.py --checkpoint data/checkpoints/caret_cpu.pt --data data/caret --split val_known --frames 64
"""

import argparse

import torch
import torch.nn.functional as F

from caret.dataset import PoseDataset
from caret.evaluate import load_model
from caret.instances import foreground_mask, match_to_truth
from caret.train import category_slots, slot_masks

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", required=True)
p.add_argument("--data", required=True)
p.add_argument("--split", default="val_known")
p.add_argument("--frames", type=int, default=64)
args = p.parse_args()

torch.set_grad_enabled(False)
model = load_model(args.checkpoint, torch.device("cpu"))[0]
N = model.config.num_categories
data = PoseDataset(args.data, args.split)
loader = torch.utils.data.DataLoader(torch.utils.data.Subset(data, range(min(args.frames, len(data)))), batch_size=8)
pixels = dict(objects=0, kept=0, other_objects_candidate=0, unclaimed_candidate=0, no_candidate=0, not_foreground=0)
missed, objects = [], 0
for batch in loader:
    index, present = category_slots(batch["category"], N)
    out = model.first_stage(batch["image"])[1]
    candidates, valid = model.candidates(out, N)
    candidates = candidates & valid[..., None, None]  # (B, M, h, w)
    truth = F.interpolate(slot_masks(batch["instance_mask"], index, present).float(), size=candidates.shape[-2:], mode="nearest-exact") > 0.5
    chosen, matched, _ = match_to_truth(candidates, truth, min_iou=1e-6)
    chosen = chosen & matched[..., None, None]  # the best-overlapping candidate, or nothing (not the truth: fixed 2026-12-24)
    foreground = foreground_mask(out["seg_logits"], model.config.foreground_opening)
    for b in range(candidates.shape[0]):
        taken = {m: n for n in range(N) if present[b, n] and matched[b, n]
                 for m in range(candidates.shape[1]) if chosen[b, n].any() and torch.equal(chosen[b, n], candidates[b, m])}  # fmt: skip
        for n in present[b].nonzero().flatten().tolist():
            t = truth[b, n]
            size = t.sum().item()
            if not size:
                continue
            objects += 1
            rest = t & foreground[b] & ~chosen[b, n]
            other = sum((rest & candidates[b, m]).sum().item() for m in taken if taken[m] != n)
            unclaimed = sum((rest & candidates[b, m]).sum().item() for m in range(candidates.shape[1]) if m not in taken)
            kept = (t & chosen[b, n]).sum().item()
            pixels["objects"] += size
            pixels["kept"] += kept
            pixels["other_objects_candidate"] += other
            pixels["unclaimed_candidate"] += unclaimed
            pixels["not_foreground"] += (t & ~foreground[b]).sum().item()
            pixels["no_candidate"] += (rest & ~candidates[b].any(0)).sum().item()
            iou = kept / (chosen[b, n] | t).sum().item()
            if iou < 0.5:
                missed.append((iou, size, kept / size, other / size, unclaimed / size, (t & ~foreground[b]).sum().item() / size,
                               chosen[b, n].sum().item() / size))  # fmt: skip

print(f"{args.checkpoint} on {args.split}: {objects} objects with pixels at the candidates' resolution")
print("shares of the objects' pixels:", ", ".join(f"{k} {v / pixels['objects']:.1%}" for k, v in pixels.items() if k != "objects"))
print(f"{len(missed)} objects whose best candidate has IoU < 0.5:")
print("  IoU  pixels  kept  in another object's candidate  in an unclaimed candidate  outside the foreground  candidate / object")
for row in sorted(missed):
    print("  {:.2f}  {:6d}  {:.2f}  {:.2f}  {:.2f}  {:.2f}  {:.2f}".format(*row))
