"""Benchmarks behind ``python -m caret bench TARGET``: each prints its figures, none asserts a time.

Targets register themselves in :data:`BENCHES`; later subsystems (dataset generation, loading,
training) add theirs here.
"""

from __future__ import annotations

import cProfile
import dataclasses
import gc
import multiprocessing
import pstats
import resource
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from caret.dataset import PoseDataset, SplitSpec, cache_dir, generate, write_models
from caret.geometry import make_transform
from caret.metrics import add, adds
from caret.models import CaRET
from caret.rotations import REPRESENTATIONS, random_rotations
from caret.runtime import native_bf16, seeded
from caret.scenes import SceneConfig, SceneRenderer, choose_scene, height_above_ground, texture_file
from caret.shapes import CATEGORIES, Catalog, build_catalog, distractor_paths
from caret.train import PRESETS, training_step


def _rate(fn: Callable[[], object], items: int, min_seconds: float = 0.5) -> float:
    """Items per second of ``fn`` (which processes ``items`` items), after one warm-up call."""
    fn()
    calls, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < min_seconds or calls < 3:
        fn()
        calls += 1
    return items * calls / elapsed


def bench_rotations(batch: int = 65536, points: int = 500, poses: int = 256, **_) -> str:
    """Throughput of the rotation maps (forward, forward + backward) and of ADD / ADD-S."""
    gen = torch.Generator().manual_seed(0)
    lines = [f"rotations: batch {batch}, float32, {torch.get_num_threads()} threads", ""]
    lines.append(f"{'map':<22}{'forward /s':>14}{'fwd+bwd /s':>14}")
    for name, rep in REPRESENTATIONS.items():
        raw = torch.randn(batch, rep.dim, generator=gen)

        def forward(raw=raw, rep=rep):
            return rep.to_matrix(raw)

        def backward(raw=raw, rep=rep):
            x = raw.clone().requires_grad_(True)
            rep.to_matrix(x).sum().backward()

        lines.append(f"{name + ' -> matrix':<22}{_rate(forward, batch):>14,.0f}{_rate(backward, batch):>14,.0f}")
    for name, rep in REPRESENTATIONS.items():
        matrices = random_rotations(batch, generator=1)
        lines.append(
            f"{'matrix -> ' + name:<22}{_rate(lambda rep=rep, matrices=matrices: rep.from_matrix(matrices), batch):>14,.0f}{'':>14}"
        )
    cloud = torch.randn(points, 3, generator=gen) * 0.05
    T_gt = make_transform(random_rotations(poses, generator=2), torch.tensor([0.0, 0.0, 0.8]))
    T_est = make_transform(random_rotations(poses, generator=3), torch.tensor([0.01, 0.0, 0.8]))
    lines += ["", f"metrics: {poses} poses x {points} points, float64", f"{'metric':<22}{'poses /s':>14}"]
    lines.append(f"{'ADD':<22}{_rate(lambda: add(T_est, T_gt, cloud), poses):>14,.0f}")
    lines.append(f"{'ADD-S':<22}{_rate(lambda: adds(T_est, T_gt, cloud), poses):>14,.0f}")
    return "\n".join(lines)


def _bench_dataset(root, frames: int, workers: int, size: int, split: str = "train"):
    """Write ``frames`` frames at ``size`` x ``size`` into split ``split`` of ``root``: (report, seconds for the models)."""

    catalog = build_catalog()
    start = time.perf_counter()
    write_models(Path(root), catalog)  # once per dataset: not part of the frame rate
    models_seconds = time.perf_counter() - start
    spec = SplitSpec(
        split,
        "train",
        seed=0 if split == "train" else 1,
        scene=SceneConfig(width=size, height=size, focal=280.0 * size / 256),
    )
    return generate(root, spec, frames, catalog=catalog, workers=workers, progress=False), models_seconds


def bench_generate(frames: int = 64, workers: int = 2, size: int = 256, data: str | None = None) -> str:
    """Frames per second of dataset generation (default scene: 4 categories + 2 distractors, shadows): in a new
    dataset, where each worker makes the convex parts of every shape it meets for the first time, and then in a
    second split of the same dataset, which reads them from its cache, as a long run mostly does."""
    with tempfile.TemporaryDirectory() as tmp:
        cold, models_seconds = _bench_dataset(tmp, frames, workers, size)
        warm, _ = _bench_dataset(tmp, frames, workers, size, split="train_again")
    return "\n".join(
        [
            f"generate: {frames} frames, {size}x{size}, 6 objects (4 categories + 2 distractors), shadows, {workers} worker(s)",
            f"  models written once per dataset: {models_seconds:.1f} s",
            f"  frames, new dataset: {cold.seconds:.1f} s incl. worker start-up -> {cold.frames_per_second:.2f} frames/s",
            f"  frames, a second split (convex parts cached): {warm.seconds:.1f} s -> {warm.frames_per_second:.2f} frames/s",
            f"  1000 frames would take about {1000 / warm.frames_per_second / 60:.1f} min",
        ]
    )


# Where a generated frame's time goes: (label, function name as cProfile reports it). The top-level phases do not
# overlap; indented ones are part of the phase above them. pybullet's own calls go through functools.partial
# (bullet_client), which cProfile does not see: they count in the Python function that makes them.
_GENERATE_PHASES = (
    ("settling the pile (physics)", "_settle"),
    ("resetting the world (ground, texture)", "_reset_world"),
    ("building the bodies", "_add_instance"),
    ("  of which convex parts (once per mesh and process: made or read)", "_cached_parts"),
    ("rendering and annotating", "_render"),
    ("  of which silhouettes (px_count_all, mask/)", "silhouette_pixels"),
    ("encoding JPEG / PNG", "encode_image"),
    ("writing the files, the JSON record too (fsync each)", "write_bytes"),
)
_COUNTED_ELSEWHERE = {"write_bytes": ("_cached_parts",)}  # callers whose writes belong to their own phase


def bench_generate_profile(
    frames: int = 64, size: int = 256, warmup: int = 8, catalog: Catalog | None = None, **_
) -> str:
    """Where the time of one frame goes: ``frames`` frames generated in this process under cProfile (after the
    ground textures and ``warmup`` frames) into a temporary dataset, with the share of each phase in
    :data:`_GENERATE_PHASES`, with Python's garbage collector off while they run (as ``timeit``); ``catalog``: the
    shapes (default: :func:`caret.shapes.build_catalog`'s)."""

    catalog = catalog or build_catalog()
    spec = SplitSpec("train", "train", seed=0, scene=SceneConfig(width=size, height=size, focal=280.0 * size / 256))
    profiler = cProfile.Profile()
    with tempfile.TemporaryDirectory() as tmp:
        write_models(Path(tmp), catalog)
        for index in range(spec.scene.texture_pool):  # made once per dataset: kept out of the frames' figures
            texture_file(str(cache_dir(tmp)), index)
        generate(tmp, spec, warmup, catalog=catalog, workers=1, progress=False)
        collecting = gc.isenabled()
        gc.collect()  # as timeit does, no collection of the caller's garbage inside the measured frames
        gc.disable()
        try:
            start = time.perf_counter()
            profiler.runcall(generate, tmp, spec, warmup + frames, catalog=catalog, workers=1, progress=False)
            total = time.perf_counter() - start
        finally:
            if collecting:
                gc.enable()
    cumulative: dict[str, float] = {}
    wanted = {name for _, name in _GENERATE_PHASES}
    for (_, _, name), (_, _, _, seconds, callers) in pstats.Stats(profiler).stats.items():  # type: ignore[attr-defined]
        if name in wanted:  # none of them is recursive, so cumulative times add up
            elsewhere = sum(c[3] for (_, _, caller), c in callers.items() if caller in _COUNTED_ELSEWHERE.get(name, ()))
            cumulative[name] = cumulative.get(name, 0.0) + seconds - elsewhere
    per_frame = 1000 * total / frames
    lines = [f"generate, profiled: {frames} frames in one process after {warmup} warm-up, {size}x{size}: {per_frame:.0f} ms a frame "
             f"(profiler included)", f"{'phase':<66}{'ms/frame':>9}{'share':>8}"]  # fmt: skip
    accounted = 0.0
    for label, name in _GENERATE_PHASES:
        ms = 1000 * cumulative.get(name, 0.0) / frames
        accounted += 0.0 if label.startswith(" ") else ms
        lines.append(f"{label:<66}{ms:>9.1f}{ms / per_frame:>8.0%}")
    lines.append(
        f"{'the rest (scene choice, poses, annotations, start-up)':<66}{per_frame - accounted:>9.1f}{(per_frame - accounted) / per_frame:>8.0%}"
    )
    return "\n".join(lines)


def bench_load(frames: int = 64, workers: int = 2, size: int = 256, data: str | None = None) -> str:
    """Samples per second read with all training targets, in this process and through a DataLoader."""

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(data) if data else Path(tmp)
        if not data:
            _bench_dataset(root, frames, workers, size)
        dataset = PoseDataset(root, "train")
        n = len(dataset)
        single = _rate(lambda: [dataset[i] for i in range(n)], n, min_seconds=1.0)
        loader = torch.utils.data.DataLoader(
            dataset, batch_size=16, shuffle=True, num_workers=workers, persistent_workers=workers > 0
        )
        parallel = _rate(lambda: [b for b in loader], n, min_seconds=2.0)
    return "\n".join(
        [
            f"load: {n} stored frames with targets (seg 128, z-map 64, heatmap 32, points)",
            f"  one process:                      {single:8.0f} samples/s",
            f"  DataLoader, {workers} workers, batch 16: {parallel:8.0f} samples/s",
        ]
    )


TRAIN_MODES = {
    "fp32 eager": {"precision": "fp32", "channels_last": False},
    "fp32 channels-last": {"precision": "fp32", "channels_last": True},
    "bf16 autocast": {"precision": "bf16", "channels_last": False},
    "bf16 autocast + channels-last": {"precision": "bf16", "channels_last": True},
    "bf16 + channels-last + torch.compile": {"precision": "bf16", "channels_last": True, "compile": True},
}


def _train_mode(args: tuple) -> dict:
    """In a fresh process: time ``steps`` training steps of a preset in one mode; peak RSS and loss."""

    root, mode, steps, batch_size, preset = args
    options = dict(TRAIN_MODES[mode])
    compiled = options.pop("compile", False)
    config = dataclasses.replace(PRESETS[preset], camera_noise=False, batch_size=batch_size, **options)
    dataset = PoseDataset(root, "train", sizes=None)  # as in training: targets come from the step
    batches = [
        torch.utils.data.default_collate([dataset[(b * batch_size + i) % len(dataset)] for i in range(batch_size)])
        for b in range(4)
    ]
    with seeded(0):
        model = CaRET(config.model)
    if config.channels_last:
        model.to(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    runner = torch.compile(model) if compiled else model  # the first steps compile (excluded from the timing)
    generator = torch.Generator().manual_seed(0)
    losses, start = [], None
    for step in range(steps + 2):
        if step == 2:  # two warm-up steps
            start = time.perf_counter()
        result = training_step(runner, batches[step % 4], config, generator)
        optimizer.zero_grad(set_to_none=True)
        result.loss.backward()
        optimizer.step()
        losses.append(result.terms["total"])
    seconds = time.perf_counter() - start
    return {
        "samples_per_second": steps * batch_size / seconds,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "loss_end": sum(losses[-5:]) / 5,
    }


def bench_train(
    frames: int = 64,
    workers: int = 2,
    size: int = 256,
    data: str | None = None,
    steps: int = 30,
    batch_size: int = 16,
    preset: str = "cpu",
) -> str:
    """Training throughput of a preset (the cpu one by default) in fp32 eager and the faster CPU settings, each in a fresh
    process (same initial weights, same batches, no data loading in the timing), and the mean loss of the
    last 5 of ``steps`` steps, to check that a faster mode learns as well."""

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(data) if data else Path(tmp)
        if not data:
            _bench_dataset(root, frames, workers, size)
        context = multiprocessing.get_context("spawn")
        results = {}
        for mode in TRAIN_MODES:
            if TRAIN_MODES[mode]["precision"] == "bf16" and not native_bf16(
                "cpu"
            ):  # emulated: ~10x slower, 30 min a mode
                results[mode] = {
                    "error": "skipped: this CPU has no native bf16 (AMX or AVX512-BF16); precision='auto' trains in fp32 here"
                }
                continue
            with context.Pool(1) as pool:
                try:
                    results[mode] = pool.apply(_train_mode, ((str(root), mode, steps, batch_size, preset),))
                except Exception as err:  # e.g. torch.compile without a working C++ compiler: report, go on
                    results[mode] = {"error": f"{type(err).__name__}: {' '.join(str(err).split())[:120]}"}
    base = results["fp32 eager"]["samples_per_second"]
    lines = [
        f"train: {preset} preset, batch {batch_size}, {steps} timed steps after 2 warm-up, {torch.get_num_threads()} threads, "
        f"CPU {torch.backends.cpu.get_cpu_capability()}, native bf16: {'yes' if native_bf16('cpu') else 'no'}",
        f"{'mode':<38}{'samples/s':>10}{'speed-up':>10}{'peak RSS MB':>13}{'loss, last 5':>14}",
    ]
    for mode, r in results.items():
        if "error" in r:
            lines.append(f"{mode:<38} unavailable ({r['error']})")
            continue
        lines.append(
            f"{mode:<38}{r['samples_per_second']:>10.1f}{r['samples_per_second'] / base:>9.2f}x{r['peak_rss_mb']:>13.0f}{r['loss_end']:>14.4f}"
        )
    return "\n".join(lines)


def bench_rest(frames: int = 100, size: int = 256, **_) -> str:
    """How objects come to rest: the lowest vertex of each settled object above the ground, per category.

    ``frames`` objects of each category are dropped alone (their lowest vertex should touch the ground: 0 mm),
    then ``frames`` piles of the default scene are dropped (no object may sink below the ground; those on the
    ground touch it, the rest lie on others).
    """

    catalog = build_catalog()
    config = SceneConfig(width=size, height=size)
    alone: dict[str, list[float]] = {c: [] for c in CATEGORIES}
    piled: dict[str, list[float]] = {c: [] for c in CATEGORIES}
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as cache, SceneRenderer(config, cache) as renderer:
        for c, category in enumerate(CATEGORIES):
            instances = catalog.instances("train", category)
            for i in range(frames):
                instance = instances[i % len(instances)]
                pile = renderer.build_pile([instance], [], np.random.default_rng([0, c, i]))
                alone[category].append(1000 * height_above_ground(instance, pile.T_world_objs[0]))
        pool = {c: catalog.instances("train", c) for c in CATEGORIES}
        distractors = distractor_paths()
        for i in range(frames):
            rng = np.random.default_rng([1, i])
            instances, extra = choose_scene(rng, pool, distractors, config)
            pile = renderer.build_pile(instances, extra, rng)
            for instance, T in zip(pile.instances, pile.T_world_objs):
                piled[instance.category].append(1000 * height_above_ground(instance, T))
    lines = [f"rest: lowest vertex of each settled object above the ground (mm), {frames} objects alone and {frames} piles per category",
             f"{'category':<10}{'alone: median':>14}{'min':>8}{'max':>8}{'within 1 mm':>13}{'piles: min':>12}{'on ground':>11}"]  # fmt: skip
    for category in CATEGORIES:
        a, b = np.array(alone[category]), np.array(piled[category])
        lines.append(f"{category:<10}{np.median(a):>14.2f}{a.min():>8.2f}{a.max():>8.2f}{np.mean(np.abs(a) <= 1):>13.0%}"
                     f"{b.min():>12.2f}{np.mean(np.abs(b) <= 1):>11.0%}")  # fmt: skip
    lines.append(f"({time.perf_counter() - start:.0f} s)")
    return "\n".join(lines)


BENCHES: dict[str, Callable[..., str]] = {
    "rotations": bench_rotations,
    "generate": bench_generate,
    "generate_profile": bench_generate_profile,
    "load": bench_load,
    "train": bench_train,
    "rest": bench_rest,
}
"""Benchmark targets by name; the dataset ones take ``frames``, ``workers``, ``size`` and ``data``."""
