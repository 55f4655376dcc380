"""How many physics steps the piles of a split take to settle (docs/dataset.md, the generation profile).

    python docs/ladder/settle_probe.py --piles 60 --warmup 40 [--distractor-rolling-friction 0.005]

Builds piles of the default train scene (4 categories + 2 distractors) in one process, as the generator does,
and counts the steps of each settling (the generator steps until every body is at rest, at most
``SceneConfig.settle_steps`` of 1/240 s), and the lowest vertex of each object of each category dropped alone (mm).
"""

import argparse
import tempfile
import time

import numpy as np

from caret.scenes import SceneConfig, SceneRenderer, choose_scene, height_above_ground
from caret.shapes import CATEGORIES, build_catalog, distractor_paths


class CountingRenderer(SceneRenderer):
    """A renderer that records the physics steps of each settling, in steps of 1/240 s."""

    steps: list[int]

    def _settle(self, bodies):
        real, count = self.client.stepSimulation, [0]
        self.client.stepSimulation = lambda: count.__setitem__(0, count[0] + 1) or real()
        try:
            super()._settle(bodies)
        finally:
            del self.client.stepSimulation  # back to the client's own
        self.steps.append(count[0] * 240 // self.config.physics_hz)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--piles", type=int, default=60)
    parser.add_argument("--warmup", type=int, default=40, help="piles first built to fill the convex-part cache")
    parser.add_argument("--physics-hz", type=int, default=240)
    parser.add_argument("--distractor-rolling-friction", type=float, default=SceneConfig.distractor_rolling_friction)
    args = parser.parse_args()
    catalog = build_catalog()
    config = SceneConfig(physics_hz=args.physics_hz, distractor_rolling_friction=args.distractor_rolling_friction)
    pool = {c: catalog.instances("train", c) for c in CATEGORIES}
    distractors = distractor_paths()
    piled = {c: [] for c in CATEGORIES}
    with tempfile.TemporaryDirectory() as cache, CountingRenderer(config, cache) as renderer:
        renderer.steps = []
        for k in range(args.warmup + args.piles):
            if k == args.warmup:
                renderer.steps, start = [], time.perf_counter()
            rng = np.random.default_rng([0, k])
            instances, extra = choose_scene(rng, pool, distractors, config)
            pile = renderer.build_pile(instances, extra, rng)
            for instance, T in zip(pile.instances, pile.T_world_objs):
                if k >= args.warmup:
                    piled[instance.category].append(1000 * height_above_ground(instance, T))
        seconds = time.perf_counter() - start
        steps = np.array(renderer.steps)  # the piles' settlings only, not those of the objects dropped alone below
        alone = {c: [1000 * height_above_ground(o, renderer.build_pile([o], [], np.random.default_rng([0, i])).T_world_objs[0])
                     for i, o in enumerate(pool[c])] for c in CATEGORIES}  # fmt: skip
    print(f"{args.physics_hz} Hz, {args.piles} piles ({len(steps)} settlings, re-drops included): steps of 1/240 s mean {steps.mean():.0f}, "
          f"10/50/90% {np.percentile(steps, 10):.0f} / {np.percentile(steps, 50):.0f} / {np.percentile(steps, 90):.0f}, "
          f"settlings at the cap of {config.settle_steps}: {np.mean(steps >= config.settle_steps):.0%}; build_pile {1000 * seconds / args.piles:.0f} ms a pile")
    for c in CATEGORIES:
        a, b = np.array(alone[c]), np.array(piled[c])
        print(f"  {c:<8} lowest vertex alone (mm): median {np.median(a):.2f}, range [{a.min():.2f}, {a.max():.2f}]; "
              f"in piles: {np.mean(np.abs(b) <= 1):.0%} within 1 mm of the ground, min {b.min():.2f}")


if __name__ == "__main__":
    main()
