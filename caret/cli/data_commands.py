"""The dataset's subcommands: ``generate`` (render a split in the BOP layout), ``mosaic`` and ``stats``."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from caret.cli.common import (
    MAX_IMAGE_SIZE,
    MAX_SCENES,
    SEED,
    UsageError,
    in_dataset_files,
    number,
    output_file,
)
from caret.errors import CaretError
from caret.runtime import SMOKE, data_dir

# Frames per split of each generate preset (an explicit --scenes wins).
DATA_PRESETS = {
    "smoke": {"train": 8, "val": 4, "test": 4},
    "cpu": {"train": 3000, "val": 200, "test": 400},
    "paper": {"train": 50000, "val": 1000, "test": 2000},
}


def _generate(args: argparse.Namespace) -> int:
    from caret.dataset import SplitSpec, check_existing, generate, repair, resumed_scene, stale_scene_files
    from caret.scenes import SceneConfig
    from caret.shapes import build_catalog

    instances = args.instances or (args.split if args.split in ("train", "val", "test") else None)
    if instances is None:
        raise UsageError(f"split {args.split!r} is not train/val/test: say which shapes it uses with --instances")
    preset = args.preset or ("smoke" if SMOKE else "cpu")
    frames = args.scenes if args.scenes is not None else DATA_PRESETS[preset].get(instances, 100)
    out = Path(args.out) if args.out else data_dir() / "caret"
    scene = SceneConfig(
        width=args.size, height=args.size, focal=args.focal * args.size / 256, per_category=args.per_category,
        distractors=args.distractors, container=args.container, shadows=not args.no_shadows, physics_hz=args.physics_hz,
        **({} if args.distractor_rolling_friction is None else {"distractor_rolling_friction": args.distractor_rolling_friction}),
    )  # fmt: skip
    chosen = () if args.distractor_rolling_friction is None else ("distractor_rolling_friction",)
    scene = resumed_scene(out, args.split, scene, chosen)  # a split made under an earlier default resumes with it
    spec = SplitSpec(args.split, instances, args.seed, args.frames_per_scene, scene)
    n_train, n_val, n_test = args.catalog
    catalog = build_catalog(
        seed=args.catalog_seed, frames=args.frames, n_train=n_train, n_val=n_val, n_test=n_test, meshes=args.meshes
    )
    check_existing(out, spec, catalog)  # a refused command changes nothing, also with --repair
    if args.repair and (out / args.split / "split.json").exists():
        stale = stale_scene_files(out, args.split)
        broken = repair(out, args.split)
        print(f"repair: {len(broken)} broken frame(s) will be rewritten" + (f": {broken[:20]}" if broken else ""))
        if stale:
            names = [str(p.relative_to(out / args.split)) for p in stale]
            print(
                f"repair: {len(stale)} scene file(s) disagree with frame_gt/: {names[:10]}; a run over their scenes' frames "
                "reassembles them (this one does for the frames from --start on)"
            )
    report = generate(
        out, spec, frames, catalog=catalog, workers=args.workers, start=args.start, progress=not args.quiet
    )
    print(
        f"{report.split_dir}: wrote {report.written} frame(s), {report.skipped} already there; "
        f"{report.seconds:.1f} s ({report.frames_per_second:.1f} frames/s with {args.workers} worker(s))"
        + (
            f"; the workers stalled {report.restarts} time(s) and were replaced (the frames are the same)"
            if report.restarts
            else ""
        )
    )
    if report.models_rewritten:
        names = [str(p.relative_to(out)) for p in report.models_rewritten]
        print(f"rewrote {len(names)} missing, broken or edited model file(s): {names[:10]}")
    return 0


def add_generate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("generate", help="render a dataset in the BOP layout (parallel, resumable)")
    p.add_argument("--out", default=None, help="dataset folder (default: data/caret)")
    p.add_argument(
        "--split", default="train", help="split folder: train, val, test or your own (then give --instances)"
    )
    p.add_argument(
        "--instances",
        choices=("train", "val", "test"),
        default=None,
        help="which catalog split the shapes come from (default: the split's name)",
    )
    p.add_argument(
        "--scenes",
        type=number(int, 0, MAX_SCENES),
        default=None,
        help=f"number of frames (one image per simulated scene; at most {MAX_SCENES}); default from --preset",
    )
    p.add_argument(
        "--preset",
        choices=sorted(DATA_PRESETS),
        default=None,
        help="frame counts (default: cpu; smoke under CARET_SMOKE)",
    )
    p.add_argument(
        "--workers",
        type=number(int, 1, 256),
        default=max(1, os.cpu_count() or 1),
        help="rendering processes (default: all cores)",
    )
    p.add_argument("--seed", type=SEED, default=0, help="frames' seed: frame k depends only on (seed, k)")
    p.add_argument(
        "--start",
        type=number(int, 0, MAX_SCENES),
        default=0,
        help="first frame (machines can share a dataset by disjoint ranges)",
    )
    p.add_argument("--frames-per-scene", type=number(int, 1, 10**6), default=1000, help="images per BOP scene folder")
    p.add_argument("--per-category", type=number(int, 1, 8), default=1, help="instances of each category per scene")
    p.add_argument("--distractors", type=number(int, 0, 20), default=2, help="distractor objects per scene")
    p.add_argument("--container", choices=("plane", "bin"), default="plane")
    p.add_argument(
        "--size",
        type=number(int, 32, MAX_IMAGE_SIZE),
        default=256,
        help=f"image width and height, pixels (32 to {MAX_IMAGE_SIZE})",
    )
    p.add_argument(
        "--focal",
        type=number(float, 0, 1e5, above=True),
        default=280.0,
        help="focal length in pixels at 256 px (scaled with --size)",
    )
    p.add_argument("--no-shadows", action="store_true")
    p.add_argument(
        "--physics-hz",
        type=int,
        choices=(120, 240, 480, 960),
        default=240,  # caret.scenes.PHYSICS_HZ, not imported: +3 s to start
        help="physics steps per second: 120 generated 18%% faster, objects alone within 0.7 mm of the ground (docs/dataset.md); every recorded result used 240",
    )
    p.add_argument(
        "--distractor-rolling-friction",
        type=number(float, 0, 1),
        default=None,
        help="the distractors' rolling friction (default: an existing split's own, else 0.02, which settles piles in a fifth "
        "fewer steps; splits whose split.json lacks the field used 0.005)",
    )
    p.add_argument(
        "--frames",
        choices=("prealigned", "permuted", "scattered"),
        default="prealigned",
        help="authoring frames of the shapes",
    )
    p.add_argument("--catalog-seed", type=SEED, default=0, help="seed of the shapes")
    p.add_argument(
        "--meshes",
        default=None,
        help="your own meshes: a folder with a manifest.json (category, symmetry, scale, split per file) instead of the parametric shapes",
    )
    p.add_argument(
        "--catalog",
        type=number(int, 1, 1000),
        nargs=3,
        metavar=("TRAIN", "VAL", "TEST"),
        default=(16, 4, 4),
        help="instances per category in each split",
    )
    p.add_argument("--repair", action="store_true", help="check every written frame and rewrite broken ones")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(run=_generate)


def _mosaic(args: argparse.Namespace) -> int:
    import cv2

    from caret.dataset import FrameStore
    from caret.io import write_bytes
    from caret.viz import image_mosaic

    if Path(args.out).suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise CaretError(f"--out {args.out}: cannot write that kind of image; end the name in .png or .jpg")
    if in_dataset_files(Path(args.out), Path(args.data)):
        raise CaretError(
            f"--out {args.out} lies among the dataset's frames or models ({args.data}): write the mosaic outside them"
        )
    out = output_file(args.out, kind="image", is_kind=lambda p: cv2.imread(str(p)) is not None)
    store = FrameStore(args.data, args.split)
    images = [store.rgb(i) for i in range(min(args.count, len(store)))]
    ok, encoded = cv2.imencode(out.suffix.lower(), cv2.cvtColor(image_mosaic(images, args.columns), cv2.COLOR_RGB2BGR))
    write_bytes(out, encoded.tobytes())
    print(f"wrote {args.out}: {len(images)} frames of {args.data}/{args.split}")
    return 0


def add_mosaic(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("mosaic", help="tile the first frames of a dataset split into one image")
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--split", default="train")
    p.add_argument("--count", type=number(int, 1, 1000), default=12)
    p.add_argument("--columns", type=number(int, 1, 100), default=4)
    p.add_argument("--out", required=True, help="image to write (.png or .jpg)")
    p.set_defaults(run=_mosaic)


def _stats(args: argparse.Namespace) -> int:
    import numpy as np

    from caret.dataset import FrameStore

    store = FrameStore(args.data, args.split)
    visib = np.array([a.visib_fract for i in range(len(store)) for a in store.annotations(i)])
    per_category: dict[str, list[float]] = {}
    for i in range(len(store)):
        for a in store.annotations(i):
            per_category.setdefault(store.models[a.obj_id].category, []).append(a.visib_fract)
    print(f"{args.data}/{args.split}: {len(store)} frames, {visib.size} annotated objects")
    print(f"visible fraction: mean {visib.mean():.3f}, median {np.median(visib):.3f}")
    for limit in (0.1, 0.2, 0.4, 0.6):
        print(f"  occluded by more than {limit:.0%}: {np.mean(visib < 1 - limit):6.1%}")
    print(f"  fully hidden or out of view (visible fraction 0): {np.mean(visib == 0):.1%}")
    for category, values in sorted(per_category.items()):
        print(f"  {category:<8} mean visible {np.mean(values):.3f} (n={len(values)})")
    return 0


def add_stats(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("stats", help="occlusion statistics of a dataset split")
    p.add_argument("--data", required=True, help="dataset folder")
    p.add_argument("--split", default="train")
    p.set_defaults(run=_stats)
