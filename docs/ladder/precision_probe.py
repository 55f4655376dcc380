"""Seconds per training step of the cpu preset in one precision and layout, to see what bf16 autocast costs on a
CPU without native bfloat16 (docs/training.md, "On a CPU without native bfloat16").

    python docs/ladder/precision_probe.py --data data/caret --precision bf16 --channels-last --steps 4

Unlike ``python -m caret bench train`` it runs the mode it is given even where ``precision="auto"`` would not use it
(the bench skips emulated bf16: 30 steps of it take half an hour there).
"""

import argparse
import dataclasses
import time

import torch

from caret.dataset import PoseDataset
from caret.models import CaRET
from caret.runtime import native_bf16, seeded
from caret.train import PRESETS, training_step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--precision", choices=("fp32", "bf16"), required=True)
    parser.add_argument("--channels-last", action="store_true")
    parser.add_argument("--steps", type=int, default=4)
    args = parser.parse_args()
    config = dataclasses.replace(PRESETS["cpu"], camera_noise=False, batch_size=16, precision=args.precision, channels_last=args.channels_last)
    dataset = PoseDataset(args.data, "train", sizes=None)
    batches = [torch.utils.data.default_collate([dataset[b * 16 + i] for i in range(16)]) for b in range(2)]
    with seeded(0):
        model = CaRET(config.model)
    if args.channels_last:
        model.to(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    generator = torch.Generator().manual_seed(0)
    for step in range(args.steps + 1):  # one warm-up step
        if step == 1:
            start = time.perf_counter()
        result = training_step(model, batches[step % 2], config, generator)
        optimizer.zero_grad(set_to_none=True)
        result.loss.backward()
        optimizer.step()
    seconds = (time.perf_counter() - start) / args.steps
    print(f"{args.precision}, channels-last {args.channels_last}: {seconds:.2f} s a step, {16 / seconds:.1f} samples/s "
          f"(CPU {torch.backends.cpu.get_cpu_capability()}, native bf16: {native_bf16('cpu')}, {torch.get_num_threads()} threads)")


if __name__ == "__main__":
    main()
