"""The trainer: joint classification + segmentation loss, Adam, validation, checkpoints, DDP.

Loss = 0.15 * classification cross-entropy + 0.85 * segmentation cross-entropy (paper,
section 3), Adam with beta1 0.9 and learning rate 0.001, batch 16. Validation examples come
from held-out frames. Under ``torchrun`` (``WORLD_SIZE`` > 1) it trains data-parallel with
DistributedDataParallel (gloo on the CPU, NCCL on GPUs); rank 0 writes everything.
"""
from __future__ import annotations

import json
import os
import shutil
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pointvotenet import atomic
from pointvotenet.allocator import keep_freed_memory
from pointvotenet.config import Config, TrainingConfig, save_config
from pointvotenet.errors import InputError
from pointvotenet.io.bop import BopDataset
from pointvotenet.layout import RunFolder, check_output_kind
from pointvotenet.model.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from pointvotenet.training.calibration import write_validation_frames
from pointvotenet.training.dataset_builder import ExampleStore, build_examples, object_model, training_frames
from pointvotenet.training.training_data import Examples


@dataclass
class TrainResult:
    """What a training run produced: the run folder, per-epoch metrics, and the best epoch."""

    run_dir: Path
    metrics: list[dict]
    best_epoch: int
    num_train: int
    num_val: int


def joint_loss(logit, seg, y_cls, y_seg, training: TrainingConfig):
    """The paper's training loss: the classifier's binary cross entropy and the segmenter's
    cross entropy over the points, weighted 0.15 / 0.85 (``training``'s weights)."""
    from torch.nn import functional as F

    return training.classification_weight * F.binary_cross_entropy_with_logits(logit, y_cls) + \
        training.segmentation_weight * F.cross_entropy(seg, y_seg)


def training_step(net, optimiser, x, y_cls, y_seg, training: TrainingConfig, dtype) -> float:
    """One optimisation step: the forward pass (autocast to ``dtype`` when that is not
    float32), the joint loss in float32, the backward pass and the optimiser's step.
    Returns the loss."""
    import torch

    with torch.autocast(x.device.type, dtype=dtype, enabled=dtype != torch.float32):
        logit, seg = net(x)
        loss = joint_loss(logit.float(), seg.float(), y_cls, y_seg, training)
    optimiser.zero_grad(set_to_none=True)
    loss.backward()
    optimiser.step()
    return float(loss.detach())


def split_by_frame(examples: ExampleStore, fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Indices of training and validation examples, whole frames held out for validation."""
    groups = np.unique(examples.groups)
    count = int(round(fraction * len(groups)))
    if fraction > 0 and len(groups) >= 2:
        count = min(max(count, 1), len(groups) - 1)
    else:
        count = 0
    held = rng.choice(groups, count, replace=False) if count else np.zeros(0, groups.dtype)
    val = np.isin(examples.groups, held)
    return np.flatnonzero(~val), np.flatnonzero(val)


def check_run_dir(run_dir: Path, obj_id: int, resume: bool, overwrite: bool = False) -> Checkpoint | None:
    """Refuse a run folder that holds another object's run, or any run without ``resume``
    (or ``overwrite``, which starts afresh and replaces its checkpoints as training goes)."""
    last = RunFolder(run_dir).last
    if not last.is_file():
        if resume:
            raise InputError("--resume given but the run folder holds no last.pt", run_dir)
        return None
    try:
        ckpt = load_checkpoint(last)
    except InputError:
        if overwrite and not resume:  # a damaged run serves no one: replaced as asked
            return None
        raise
    if ckpt.obj_id != obj_id:
        raise InputError(f"holds a checkpoint of object {ckpt.obj_id}, not {obj_id}; choose another run folder", last)
    if overwrite and not resume:
        return None
    if not resume:
        raise InputError("already holds a training run of this object; pass --resume, --overwrite or another folder", last)
    return ckpt


@contextmanager
def _replacing_run(run_dir: Path, obj_id: int, resume: bool, overwrite: bool):
    """With ``overwrite`` over an existing run (rank 0 only): move the old run aside for the
    time of the block, put it back if the block fails, delete it if the block succeeds."""
    if not (overwrite and not resume and RunFolder(run_dir).last.is_file() and int(os.environ.get("RANK", "0")) == 0):
        yield
        return
    check_run_dir(run_dir, obj_id, resume, overwrite)  # another object's run is never replaced
    aside = run_dir.with_name(f".{run_dir.name}.replaced")
    if aside.exists():
        raise InputError(f"holds the run that an earlier --overwrite of {run_dir} set aside and did not finish; "
                         f"move it back or delete it", aside)
    os.replace(run_dir, aside)
    try:
        yield
    except BaseException:
        shutil.rmtree(run_dir, ignore_errors=True)
        os.replace(aside, run_dir)
        raise
    shutil.rmtree(aside)


def train(
    dataset_dir: str | Path,
    obj_id: int,
    run_dir: str | Path,
    config: Config,
    split: str = "train",
    use_rgb: bool = True,
    device: str = "cpu",
    seed: int = 0,
    resume: bool = False,
    cache_dir: str | Path | None = None,
    progress: bool = True,
    log=print,
    epochs: int | None = None,
    overwrite: bool = False,
    workers: int = 1,
) -> TrainResult:
    """Train the PointVoteNet classifier and segmenter for one object.

    Args:
        dataset_dir: a BOP dataset with annotated frames in ``split``.
        obj_id: the object to learn.
        run_dir: output folder: ``best.pt``, ``last.pt``, ``config.yaml``, ``metrics.jsonl`` and
            ``validation_frames.json`` (the held-out frames, for :mod:`pointvotenet.training.calibration`).
        config: the full config; on ``resume`` the run's own config is used instead.
        use_rgb: add RGB to the point features.
        device: ``cpu`` or ``cuda`` (``cuda:N``).
        seed: seeds example generation, the validation split, initialisation and batching.
        resume: continue from ``run_dir/last.pt``.
        epochs: total epochs, overriding the config's (to extend a resumed run: the decayed
            epochs are then the new last ones, those already trained stay as they were).
        overwrite: start afresh in a folder that holds a run of the same object. The old run
            is replaced as one step: it moves aside to ``.<name>.replaced`` beside it while the
            new one trains, comes back when training fails or is interrupted, and is deleted
            when it succeeds. A reader of the folder sees the old run or the new one, never
            parts of both.
        cache_dir: where generated examples are cached (None: no cache).
        workers: processes that build the examples (:func:`~pointvotenet.training.dataset_builder.build_examples_for_objects`;
            one under torchrun, whose ranks share the frames).

    Sets glibc's malloc to keep freed memory for reuse, as the detector does
    (:func:`~pointvotenet.allocator.keep_freed_memory`).
    """
    import torch
    import torch.distributed as dist
    from tqdm import tqdm

    from pointvotenet.model.network import PointVoteNet, torch_dtype

    keep_freed_memory()

    check_output_kind(run_dir, "run")
    with _replacing_run(Path(run_dir), obj_id, resume, overwrite):
        run_dir = Path(run_dir)
        world = int(os.environ.get("WORLD_SIZE", "1"))
        distributed = world > 1
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise InputError("--device cuda was asked for but no CUDA device is available")
        if distributed and not dist.is_initialized():
            dist.init_process_group(backend="nccl" if device.startswith("cuda") else "gloo")
        rank = dist.get_rank() if distributed else 0
        if distributed and device.startswith("cuda"):
            device = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
        main = rank == 0
        dataset = BopDataset(dataset_dir)
        dataset.object(obj_id)
        previous = check_run_dir(run_dir, obj_id, resume, overwrite)
        if previous is not None:
            config = previous.config
            use_rgb = previous.use_rgb
        if epochs is not None:
            config.training.epochs = epochs
        if distributed and cache_dir is None:
            cache_dir = run_dir / "cache"
        torch.manual_seed(seed)
        model = object_model(dataset, obj_id, config, seed)
        # Every rank builds its own share of the example shards and reads the others' from the cache.
        examples = build_examples(dataset, split, model, config, use_rgb, seed, cache_dir, progress and main, rank,
                                  world, workers if world == 1 else 1)
        train_idx, val_idx = split_by_frame(examples, config.training.validation_fraction, np.random.default_rng(seed))
        num_points, in_channels = examples.shape
        net = PointVoteNet(in_channels, model.num_keypoints, config.network).to(device)
        optimiser = torch.optim.Adam(net.parameters(), lr=config.training.learning_rate,
                                     betas=(config.training.adam_beta1, 0.999))
        metrics: list[dict] = []
        start_epoch, best_score = 0, -1.0
        if previous is not None:
            net.load_state_dict(previous.state_dict)
            if previous.optimizer is not None:
                optimiser.load_state_dict(previous.optimizer)
            metrics, start_epoch, best_score = previous.metrics, previous.epoch, previous.best_score
        wrapped = torch.nn.parallel.DistributedDataParallel(net) if distributed else net
        t_cfg = config.training
        if main:
            run_dir.mkdir(parents=True, exist_ok=True)
            if previous is None:  # a fresh network: a threshold calibrated for an earlier one does not apply
                RunFolder(run_dir).calibration.unlink(missing_ok=True)
            save_config(config, RunFolder(run_dir).config)
            frames = training_frames(dataset, split, obj_id)
            write_validation_frames(run_dir, split, [frames[g] for g in np.unique(examples.groups[val_idx])])
            log(f"object {obj_id}: {model.num_keypoints} keypoints, {len(train_idx)} training and {len(val_idx)} "
                f"validation examples of {num_points} points x {in_channels} features")
            if not len(val_idx):
                warnings.warn(f"{dataset_dir}: the frames showing object {obj_id} are too few to hold one out for "
                              f"validation: accuracies are measured on the training examples, and calibration needs "
                              f"validation frames", stacklevel=2)
        dtype = torch_dtype(t_cfg.network_dtype, device)
        for epoch in range(start_epoch, t_cfg.epochs):
            wrapped.train()
            torch.manual_seed(seed * 100003 + epoch)  # dropout draws depend on the epoch only: resumable
            order = np.random.default_rng([seed, epoch]).permutation(train_idx)
            if distributed:  # equal shards: every rank must take the same number of steps
                order = order[: len(order) - len(order) % world][rank::world]
            lr = learning_rate(t_cfg, epoch)
            for group in optimiser.param_groups:
                group["lr"] = lr
            batch = t_cfg.batch_size
            steps = max(len(order) // batch, 1)  # drop the last partial batch (batch norm needs > 1)
            total, started = 0.0, time.perf_counter()
            bar = tqdm(range(steps), desc=f"epoch {epoch + 1}/{t_cfg.epochs}", unit="batch",
                       disable=not (progress and main), leave=False)
            cutting = np.random.default_rng([seed, epoch, 1])  # the batches' point counts: resumable too
            for step in bar:
                picked = examples.batch(order[step * batch:(step + 1) * batch])
                if t_cfg.point_counts:
                    picked = cut_points(picked, int(cutting.choice(t_cfg.point_counts)), cutting)
                x, y_cls, y_seg = batch_tensors(picked, device)
                total += training_step(wrapped, optimiser, x, y_cls, y_seg, t_cfg, dtype)
                bar.set_postfix(loss=f"{total / (step + 1):.4f}")
            bar.close()
            if not main:
                continue
            record = {"epoch": epoch + 1, "loss": total / steps, "seconds": time.perf_counter() - started,
                      "lr": lr}
            record.update(evaluate_examples(net, examples, val_idx if len(val_idx) else train_idx, device))
            record["accuracy_on"] = "validation" if len(val_idx) else "training"
            metrics.append(record)
            score = record["cls_acc"] + record["fg_seg_acc"]
            ckpt = Checkpoint(config, model, use_rgb, in_channels, {k: v.cpu() for k, v in net.state_dict().items()},
                              epoch + 1, metrics, optimiser.state_dict(), max(best_score, score))
            if score > best_score:
                best_score = score
                save_checkpoint(RunFolder(run_dir).best, ckpt)
            save_checkpoint(RunFolder(run_dir).last, ckpt)
            atomic.write_text(RunFolder(run_dir).metrics, "".join(json.dumps(m) + "\n" for m in metrics))
            on = "val" if len(val_idx) else "train (no validation frame)"
            log(f"epoch {epoch + 1:3d}  loss {record['loss']:.4f}  {on} cls acc {record['cls_acc']:.3f}  "
                f"seg acc {record['seg_acc']:.3f}  fg seg acc {record['fg_seg_acc']:.3f}  ({record['seconds']:.1f} s)")
        if distributed:
            dist.barrier()
        best_epoch = int(max(metrics, key=lambda m: m["cls_acc"] + m["fg_seg_acc"])["epoch"]) if metrics else 0
        return TrainResult(run_dir, metrics, best_epoch, len(train_idx), len(val_idx))


def learning_rate(t_cfg, epoch: int) -> float:
    """The learning rate of a 0-based epoch: the base rate, times the decay factor in the last
    ``decay_epochs`` epochs."""
    decayed = t_cfg.decay_epochs > 0 and epoch >= t_cfg.epochs - t_cfg.decay_epochs
    return t_cfg.learning_rate * (t_cfg.decay_factor if decayed else 1.0)


def cut_points(batch: Examples, count: int, rng: np.random.Generator) -> Examples:
    """The batch with each example cut to ``count`` of its points, a uniform random share of
    them (the examples are uniform sphere samples, so this is a uniform sample of ``count``),
    their xyz centred again on their own mean as the detector centres its samples."""
    size = batch.features.shape[1]
    if count >= size:
        return batch
    keep = np.argsort(rng.random((len(batch.classes), size)), axis=1)[:, :count]
    features = np.take_along_axis(batch.features, keep[..., None], axis=1)
    features[..., :3] -= features[..., :3].mean(axis=1, keepdims=True)
    return replace(batch, features=features, labels=np.take_along_axis(batch.labels, keep, axis=1))


def batch_tensors(batch: Examples, device: str):
    """``(x (B, C, N), classes (B,) float, labels (B, N))`` of a batch of examples, on ``device``."""
    import torch

    x = torch.from_numpy(np.ascontiguousarray(batch.features)).permute(0, 2, 1).contiguous()
    return x.to(device), torch.from_numpy(batch.classes).float().to(device), torch.from_numpy(batch.labels).to(device)


def evaluate_examples(net, examples: ExampleStore, index, device, batch: int = 64) -> dict[str, float]:
    """Classification accuracy, segmentation accuracy (all points) and on object points of positives."""
    import torch

    net.eval()
    correct_cls = correct_seg = count_seg = correct_fg = count_fg = 0
    with torch.no_grad():
        for lo in range(0, len(index), batch):
            x, classes, y = batch_tensors(examples.batch(index[lo:lo + batch]), "cpu")
            logit, seg = net(x.to(device))
            pred = seg.argmax(dim=1).cpu()
            correct_cls += int(((logit.cpu() > 0).float() == classes).sum())
            correct_seg += int((pred == y).sum())
            count_seg += y.numel()
            fg = (y > 0) & (classes > 0)[:, None]
            correct_fg += int((pred[fg] == y[fg]).sum())
            count_fg += int(fg.sum())
    return {
        "cls_acc": correct_cls / max(len(index), 1),
        "seg_acc": correct_seg / max(count_seg, 1),
        "fg_seg_acc": correct_fg / max(count_fg, 1),
    }


def train_objects(
    dataset_dir: str | Path,
    obj_ids: list[int] | None,
    models_dir: str | Path,
    config: Config,
    split: str = "train",
    use_rgb: bool = True,
    device: str = "cpu",
    seed: int = 0,
    cache_dir: str | Path | None = None,
    progress: bool = True,
    log=print,
    calibrate: bool = True,
    workers: int = 1,
) -> dict[int, TrainResult | None]:
    """Train every object of a list (None: all of the dataset's) into a model set, one run each.

    The examples of all objects are built first, in one pass over the frames (each frame
    read, thinned and given its features once; :func:`build_examples_for_objects`). Then
    each object is trained and calibrated in turn. Rerun, it resumes: an object whose run has
    all its epochs (and, with ``calibrate``, its calibration) is not touched, one with a
    ``last.pt`` continues from it. The manifest names the preset; a model set of another
    preset is refused. Returns each object's result (None for one already finished). Sets
    glibc's malloc as :func:`train` does. ``workers`` processes build the examples and
    detect the calibration frames (the same examples and poses).
    """
    from pointvotenet.layout import ModelSet
    from pointvotenet.training.calibration import calibrate_run
    from pointvotenet.training.dataset_builder import build_examples_for_objects

    keep_freed_memory()

    dataset = BopDataset(dataset_dir)
    ids = sorted(dataset.objects) if obj_ids is None else list(dict.fromkeys(obj_ids))
    unknown = [i for i in ids if i not in dataset.objects]
    if unknown:
        raise InputError(f"has no object {', '.join(map(str, unknown))}; its objects are "
                         f"{', '.join(map(str, sorted(dataset.objects)))}", dataset.models_dir / "models_info.json")
    models = ModelSet(Path(models_dir))
    check_output_kind(models.root, "model set")
    manifest = models.read_manifest()
    if manifest and manifest.get("preset") != config.name:
        raise InputError(f"holds a model set of preset {manifest.get('preset')!r}, not {config.name!r}: "
                         "one model set, one preset; choose another --out", models.manifest)
    models.root.mkdir(parents=True, exist_ok=True)
    cache_dir = Path(cache_dir) if cache_dir is not None else models.root / "cache"
    pending = [i for i in ids if not _finished(models.run(i), config, calibrate)]
    if pending:
        built = {i: object_model(dataset, i, config, seed) for i in pending}
        rank, world = int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))  # torchrun's
        build_examples_for_objects(dataset, split, built, config, use_rgb, seed, cache_dir, progress and rank == 0,
                                   rank, world, workers if world == 1 else 1)
    results: dict[int, TrainResult | None] = {}
    done = sorted(set(manifest.get("objects", [])))  # finished before, by this call or another
    for obj_id in ids:
        run = models.run(obj_id)
        if obj_id not in pending:
            log(f"object {obj_id}: finished earlier in {run.root}")
            results[obj_id] = None
            continue
        resume = run.last.is_file()
        results[obj_id] = train(dataset_dir, obj_id, run.root, config, split, use_rgb, device, seed, resume,
                                cache_dir, progress, log)
        if int(os.environ.get("RANK", "0")) != 0:  # under torchrun, rank 0 calibrates and writes
            continue
        if calibrate and not results[obj_id].num_val:
            warnings.warn(f"{run.root}: not calibrated: training held out no validation frame (too few frames of "
                          f"object {obj_id}); every verified pose will be reported", stacklevel=2)
        elif calibrate:
            calibration = calibrate_run(run.root, dataset_dir, device=device, seed=seed, progress=progress,
                                        workers=workers)
            log(f"calibrated {run.root}: {calibration.summary()}")
        done = sorted(set(done) | {obj_id})
        models.write_manifest({"dataset": str(Path(dataset_dir)), "split": split, "preset": config.name,
                               "objects": done, "rgb": use_rgb, "calibrated": calibrate})
    return results


def _finished(run, config: Config, calibrate: bool) -> bool:
    """Has this run trained all of the preset's epochs (and been calibrated, when asked)?"""
    if not run.last.is_file() or (calibrate and not run.calibration.is_file()):
        return False
    return load_checkpoint(run.last).epoch >= config.training.epochs
