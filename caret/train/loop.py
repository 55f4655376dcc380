"""The training loop: epochs of seeded draws, resumable exactly from the checkpoint of any epoch (:func:`train`)."""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import torch
import torch.distributed as dist
from torch import Tensor
from torch.nn.parallel import DistributedDataParallel
from tqdm.auto import tqdm

from caret.dataset import PoseDataset
from caret.errors import CaretError
from caret.io import write_bytes
from caret.models import CaRET
from caret.runtime import device as default_device
from caret.runtime import epoch_generator, evaluating, seeded, uses_bf16
from caret.train.checkpoints import CheckpointError, load_checkpoint, run_logs, save_checkpoint
from caret.train.config import LOSS_TERMS, TrainConfig
from caret.train.objective import naming_step, training_step


def distributed_context() -> tuple[int, int]:
    """``(rank, world_size)``; joins the process group when launched by ``torchrun`` with several processes
    (NCCL on CUDA, gloo on the CPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), dist.get_world_size()


class TrainingError(CaretError, RuntimeError):
    """A run that cannot go on (a non-finite loss or weights); the last checkpoint is left as it was."""


def epoch_indices(n: int, config: TrainConfig, epoch: int) -> list[int]:
    """The frames of an epoch: ``frames_per_epoch`` draws with replacement, from ``(seed, epoch)``."""
    return torch.randint(n, (config.frames_per_epoch,), generator=epoch_generator(config.seed, epoch, 0)).tolist()


_NAMING_WARMUP_STEPS = 50  # the probe's (docs/training.md, row F6); the naming epochs have a few hundred steps


def _naming_lr(config: TrainConfig, epoch: int, step: int, steps_per_epoch: int) -> float:
    """The naming epochs' learning rate at ``step`` of ``epoch``: a linear warm-up, then a cosine to 0."""
    done = (epoch - (config.epochs - config.naming_epochs)) * steps_per_epoch + step
    progress = done / max(config.naming_epochs * steps_per_epoch, 1)
    return config.naming_lr * min(1.0, (done + 1) / _NAMING_WARMUP_STEPS) * 0.5 * (1 + math.cos(math.pi * progress))


def train(
    data: str | Path,
    out: str | Path,
    config: TrainConfig,
    *,
    split: str = "train",
    resume: bool = False,
    device: torch.device | None = None,
    progress: bool = True,
    stop_after: int | None = None,
    init: str | Path | None = None,
) -> list[dict]:
    """Train CaRET on a stored split; a checkpoint (``out/last.pt``) and a log line (``out/log.jsonl``) per epoch.

    Args:
        data: dataset folder (:func:`caret.dataset.generate`).
        out: run folder.
        config: the run's settings.
        split: split to train on.
        resume: continue from ``out/last.pt`` (refused if it was written with another configuration).
        device: default :func:`caret.runtime.device`.
        progress: show a progress bar.
        stop_after: stop once this many epochs are done (the schedule still spans ``config.epochs``), e.g.
            to split a run into sessions.
        init: a new run starts from this checkpoint's weights (a run's ``last.pt`` or an exported file) with a
            fresh optimizer and schedule, e.g. naming epochs on a trained model (``--set epochs=K --set
            naming_epochs=K --set model.crop.namer=true``). Its architecture must be the config's, except that
            a namer it lacks starts as the config says. Recorded in each log row's ``init``; the checkpoints
            keep its log and those it started from (:func:`training_history`).

    Returns:
        The log: one dict per epoch with every loss term, the learning rate, the throughput, ``crop_masks``,
        ``bf16`` (whether the epoch ran under bf16 autocast: ``precision="auto"`` decides per machine), and
        ``canonical_poses`` (:func:`canonical_poses` of the split's instances after the epoch).

    Under ``torchrun --nproc_per_node K`` (DistributedDataParallel) each process takes every K-th frame of an
    epoch, so the global batch is ``K * batch_size``; rank 0 writes the checkpoints and the log.
    """
    out = Path(out)
    rank, world = distributed_context()
    device = device or default_device()
    dataset = PoseDataset(data, split, sizes=None)  # targets are built in the step, for the predicted origin
    with seeded(config.seed):
        model = CaRET(config.model)
    model.to(device)
    if config.channels_last:
        model.to(memory_format=torch.channels_last)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)  # wd 0: Adam
    scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(
        optimizer, T_max=max(config.epochs - config.naming_epochs, 1)
    )
    log: list[dict] = []
    earlier_logs: list[list[dict]] = []  # of the runs this one started from (init), oldest first
    start_epoch = 0
    checkpoint = out / "last.pt"
    if init is not None and resume:
        raise CheckpointError(
            "init starts a new run from a model's weights and resume continues a run: give one of them"
        )
    if resume:
        if not checkpoint.exists():
            orphan = (
                " (move its log.jsonl away first: it holds an earlier run's log)"
                if (out / "log.jsonl").exists()
                else ""
            )
            raise CheckpointError(
                f"{checkpoint} does not exist, so there is nothing to resume: drop --resume to start the run{orphan}"
            )
        state = load_checkpoint(checkpoint, config)
        if "branch_training" in state:
            raise CheckpointError(
                f"{checkpoint} was written by train-branches: resume it with `python -m caret train-branches --resume`"
            )
        if state.get("kind") == "weights":
            raise CheckpointError(f"{checkpoint} holds exported weights without the optimizer: it cannot be resumed")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        start_epoch = state["epoch"]
        *earlier_logs, log = run_logs(state)
    elif checkpoint.exists():
        raise CheckpointError(f"{checkpoint} exists: pass --resume to continue it, or choose another --out")
    elif (out / "log.jsonl").exists():  # a run whose checkpoint was deleted (e.g. a damaged one): keep its log
        raise CheckpointError(f"{out / 'log.jsonl'} holds the log of an earlier run whose last.pt is gone: move the log away to "
                              "start again in this folder, or choose another --out")  # fmt: skip
    if init is not None:
        earlier_logs = _load_initial_weights(model, init)
    elif config.branch_epochs and not resume:
        raise TrainingError("branch epochs train the crop branches of a trained model, whose first stage and canonical frame stay "
                            "as they are: start from one with --init (or set branch_epochs=0)")  # fmt: skip
    elif config.naming_epochs == config.epochs and not resume:
        raise TrainingError("every epoch is a naming epoch, so the namer would name the candidates of an untrained model: "
                            "start from a trained one with --init, or set naming_epochs below epochs")  # fmt: skip
    known = _training_models(dataset)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        write_bytes(out / "config.json", (json.dumps(config.to_json(), indent=2, sort_keys=True) + "\n").encode())
    runner = model
    if world > 1:
        # find_unused_parameters: the first stage and a frozen canonical module leave parameters without gradients
        runner = DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None, find_unused_parameters=True
        )
    for epoch in range(start_epoch, min(config.epochs, stop_after or config.epochs)):
        row = _train_epoch(
            runner, model, optimizer, dataset, config, epoch, device, progress and rank == 0, rank, world
        )
        row.setdefault("lr", optimizer.param_groups[0]["lr"])
        origin = str(init) if init is not None else log[0].get("init") if log else None
        if origin:
            row["init"] = origin
        row["bf16"] = uses_bf16(config.precision, device)  # what precision="auto" chose on this machine
        if not all(bool(torch.isfinite(v).all()) for v in model.state_dict().values() if v.is_floating_point()):
            raise TrainingError(
                f"the weights became non-finite in epoch {epoch + 1}; {checkpoint} is kept as it was: lower the learning rate"
            )
        row["canonical_poses"] = canonical_poses(model, known, config.num_points)
        scheduler.step()
        log.append(row)
        if rank == 0:
            save_checkpoint(checkpoint, model, optimizer, scheduler, epoch + 1, config, log, earlier_logs)
            write_bytes(out / "log.jsonl", "".join(json.dumps(r, sort_keys=True) + "\n" for r in log).encode())
        if world > 1:
            dist.barrier()
    return log


def _load_initial_weights(model: CaRET, path: str | Path) -> list[list[dict]]:
    """``model`` takes the weights of the checkpoint at ``path``; only a namer (``model.crop.namer``; it starts as a
    copy in the naming epochs), a centre head (``model.centre_head``; it starts untrained) or a fine head (``model.fine_head``;
    it starts at zero) may be missing from it.
    Returns the logs of that checkpoint's training, oldest first (the earlier logs of a run started from it)."""
    state = load_checkpoint(Path(path))
    weights = state["model"]
    ours = model.state_dict()
    differ = [
        k for k in ours if k not in weights and not k.startswith(("crop_branch.namer", "centre_head.", "fine_head."))
    ]
    differ += [k for k, v in weights.items() if k not in ours or ours[k].shape != v.shape]
    if differ:
        names = ", ".join(differ[:4]) + (", ..." if len(differ) > 4 else "")
        raise CheckpointError(f"{path} holds another architecture than this run's config (weights {names} differ): start from "
                              "a checkpoint of the same preset and model settings")  # fmt: skip
    model.load_state_dict(weights, strict=False)
    return run_logs(state)


def _training_models(dataset: PoseDataset) -> dict[int, Tensor]:
    """The object models that appear in a split's frames (the known instances): ``{obj_id: (P, 3) points}``."""
    store = dataset.store
    seen = sorted({a.obj_id for i in range(len(store)) for a in store.annotations(i)})
    return {k: torch.from_numpy(store.models[k].points) for k in seen if store.models[k].class_id > 0}


@torch.no_grad()
def canonical_poses(model: CaRET, points: dict[int, Tensor], num_points: int) -> dict[str, list]:
    """``T_canon_obj`` that the canonical module gives each instance (its first ``num_points`` points, no
    noise), as nested lists keyed by ``obj_id`` (for the log: the learned canonical pose over epochs,
    thesis Fig. 5.5-5.7). Empty for the baseline."""
    if model.canonical is None or not points:
        return {}
    device = next(model.parameters()).device
    ids = list(points)
    cloud = torch.stack([points[k][:num_points] for k in ids]).to(device)  # (I, P, 3)
    with evaluating(model):
        T = model.canonical(model.pointnet(cloud)).cpu()
    return {str(k): [[round(float(x), 5) for x in row] for row in T[i]] for i, k in enumerate(ids)}


def _train_epoch(
    runner,
    model,
    optimizer,
    dataset,
    config: TrainConfig,
    epoch: int,
    device,
    progress: bool,
    rank: int = 0,
    world: int = 1,
) -> dict:
    """One epoch; ``runner`` is ``model`` or its DistributedDataParallel wrapper."""
    naming = epoch >= config.epochs - config.naming_epochs
    if naming:  # the namer alone; the rest as at test time
        if not bool(model.crop_branch.namer_ready):
            model.crop_branch.start_namer()
        model.eval().requires_grad_(False)
        model.crop_branch.namer.train().requires_grad_(True)
    elif epoch < config.branch_epochs:  # the crop branches alone; the rest as at test time
        model.eval().requires_grad_(False)
        for branch in (model.crop_branch, model.crop_translation):
            if branch is not None:
                branch.train().requires_grad_(True)
    else:
        model.train().requires_grad_(True)
        if model.canonical is not None:
            frozen = config.freeze_canonical_after is not None and epoch >= config.freeze_canonical_after
            model.canonical.requires_grad_(not frozen)
    first_stage_only = epoch < config.first_stage_epochs
    branches_only = not naming and epoch < config.branch_epochs
    crop_masks = "true" if epoch < config.true_crop_epochs else config.crop_masks
    subset = torch.utils.data.Subset(dataset, epoch_indices(len(dataset), config, epoch)[rank::world])
    loader = torch.utils.data.DataLoader(
        subset, batch_size=config.batch_size, shuffle=False, num_workers=config.workers, drop_last=False
    )
    generator = epoch_generator(config.seed, epoch, 1 + 2 * rank)
    sums = {k: 0.0 for k in LOSS_TERMS}
    steps, frames, began = 0, 0, time.perf_counter()
    epoch_lr = [group["lr"] for group in optimizer.param_groups]  # the cosine's value, set by the scheduler
    for batch in tqdm(loader, desc=f"epoch {epoch + 1}/{config.epochs}", disable=not progress, leave=False):
        batch = {k: v.to(device) for k, v in batch.items()}
        if naming:
            lr = _naming_lr(config, epoch, steps, len(loader))
            for group in optimizer.param_groups:
                group["lr"] = lr
        elif config.warmup_steps:
            warm = min(1.0, (epoch * len(loader) + steps + 1) / config.warmup_steps)
            for group, lr in zip(optimizer.param_groups, epoch_lr):
                group["lr"] = lr * warm
        result = (
            naming_step(runner, batch, config, generator)
            if naming
            else training_step(runner, batch, config, generator, first_stage_only, crop_masks, branches_only)
        )
        finite = math.isfinite(result.terms["total"])
        if world > 1:  # every process stops at the same step (alone, one would leave the others waiting)
            flag = torch.tensor([0.0 if finite else 1.0], device=device)
            dist.all_reduce(flag)
            if finite and float(flag) > 0:
                raise TrainingError(f"non-finite loss on another process in epoch {epoch + 1}, step {steps + 1}; the checkpoint "
                                    f"of epoch {epoch} is kept as it was (that process's error names the terms)")  # fmt: skip
        if not finite:
            bad = ", ".join(f"{k} {v}" for k, v in result.terms.items() if not math.isfinite(v))
            raise TrainingError(f"non-finite loss in epoch {epoch + 1}, step {steps + 1} ({bad}); the checkpoint of epoch {epoch} is "
                                "kept as it was. Check the data for NaN or inf values (python -m caret stats), or lower the learning rate")  # fmt: skip
        optimizer.zero_grad(set_to_none=True)
        result.loss.backward()
        if naming and world > 1:  # the namer runs outside the DistributedDataParallel wrapper: average by hand
            for p in model.crop_branch.namer.parameters():
                dist.all_reduce(p.grad)
                p.grad /= world
        optimizer.step()
        for k in LOSS_TERMS:
            sums[k] += result.terms[k]
        steps += 1
        frames += batch["image"].shape[0]
    for group, lr in zip(optimizer.param_groups, epoch_lr):
        group["lr"] = lr  # the scheduler's recursive cosine continues from its own value
    seconds = time.perf_counter() - began
    means = torch.tensor([sums[k] / max(steps, 1) for k in LOSS_TERMS] + [float(frames)], dtype=torch.float64)
    if world > 1:  # the log reports the mean over processes and the frames of all of them
        means_device = means.to(device)
        dist.all_reduce(means_device)
        means = means_device.cpu()
        means[:-1] /= world
    row = {
        "epoch": epoch + 1,
        "stage": "naming" if naming else "first" if first_stage_only else "branches" if branches_only else "full",
        "crop_masks": "matched" if naming else crop_masks,
        **{f"loss_{k}": float(v) for k, v in zip(LOSS_TERMS, means[:-1])},
        "frames_per_second": float(means[-1]) / seconds if seconds > 0 else math.nan,
        "seconds": seconds,
        "world_size": world,
    }
    if naming:
        row["lr"] = _naming_lr(
            config, epoch, 0, len(loader)
        )  # the epoch's first step's (the naming epochs set their own)
    return row
