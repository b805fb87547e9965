"""`lerobot-tfd-train`: fine-tune a visual encoder with the Task Fusion Decoder on FHO clips.

    lerobot-tfd-train --encoder=r3m-resnet18 --data.root=data/sim_fho --decoder.tasks=all --steps=2000 \\
        --batch_size=8
    accelerate launch --num_processes=4 -m lerobot_tfd.train --encoder=egovlp-timesformer \\
        --encoder_weights=egovlp.pth --data.root=/data/ego4d/v1 --batch_size=16 --steps=60000

One readable loop (nanoGPT's shape) on HF Accelerate, so the same command runs on a CPU, a GPU, or several
GPUs and machines. Each step: a batch of contract samples (`lerobot_tfd.data.contract`) -> `TFDModel` ->
`TFDCriterion` (OSCC CE, PNR KL, SCOD set loss, uncertainty-weighted) -> backward -> clip -> AdamW ->
schedule. Checkpoints (`output_dir/checkpoints/<step>/`, `last` -> newest; `lerobot_tfd.train_checkpoints`)
are written atomically and hold everything a resumed run needs to continue exactly: weights (safetensors),
optimizer, scheduler, RNG states and the position in the data (`lerobot_tfd.train_progress.TrainState`). At
the end the fine-tuned encoder -- the decoder dropped -- is saved as a `TFDEncoder` in `output_dir/encoder/`
with a model card, and optionally pushed to the Hub.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import torch
from accelerate import Accelerator
from accelerate.utils import DistributedDataParallelKwargs, gather_object, send_to_device
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from lerobot_tfd.cli import run_cli
from lerobot_tfd.data.baselines import FHOBaselines
from lerobot_tfd.data.fho_dataset import EmptySplitError, FHODataset, fho_collate
from lerobot_tfd.data.intervals import metric_intervals
from lerobot_tfd.data.metrics import FHOMetrics
from lerobot_tfd.encoders import check_weights_given, load_encoder
from lerobot_tfd.fusion import FusionConfig, TFDCriterion, TFDModel
from lerobot_tfd.rundir import atomic_dir, atomic_write_json, check_same_settings, clean_stale_in, machine
from lerobot_tfd.train_checkpoints import (
    CHECKPOINTS,
    Trainable,
    last_checkpoint,
    load_checkpoint,
    prune_checkpoints,
    read_train_config,
    save_checkpoint,
)
from lerobot_tfd.train_curves import CURVES_FILE, plot_learning_curves
from lerobot_tfd.train_progress import EpochSampler, RunningLog, SkipLog, TrainState

logger = logging.getLogger("lerobot_tfd.train")


@dataclass
class DataConfig:
    """FHO data (Ego4D layout, see `lerobot_tfd.data.fho_dataset`).

    Args:
        root: the FHO root, e.g. `<ego4d>/v1` or a `lerobot-tfd-synth` output.
        source: frames from `video`, `jpeg` or `auto`.
        image_size: frame side (default: the encoder's input size).
        train_split, val_split: annotation splits; `val_split=null` skips validation.
        num_workers: DataLoader worker processes.
        skip_bad: skip and count clips with bad annotations or unreadable frames instead of stopping.
        crop_scale_min: smallest area fraction of the training random resized crop.
        flip: horizontal flips at training.
    """

    root: str = "data/sim_fho"
    source: str = "auto"
    image_size: int | None = None
    train_split: str = "train"
    val_split: str | None = "val"
    num_workers: int = 2
    skip_bad: bool = False
    crop_scale_min: float = 0.5
    flip: bool = True


@dataclass
class WandbConfig:
    enable: bool = False
    project: str = "lerobot_tfd"
    entity: str | None = None
    mode: str | None = None


@dataclass
class TrainConfig:
    """`lerobot-tfd-train` options (LeRobot's names where LeRobot has one).

    Args:
        encoder: backbone name, saved TFDEncoder directory or Hub id (default: the ImageNet
            EfficientNet-Lite0, whose weights install with the package).
        encoder_weights: original R3M / MVP / EgoVLP checkpoint to import into the backbone; `random` for a
            randomly initialised one. A backbone with no installed weights needs one of the two (refused
            otherwise: TFD on a random network is rarely what was meant).
        decoder: Task Fusion Decoder settings (`--decoder.num_layers=...`): `decoder.tasks` is the task set
            (`all`, `time` = OSCC + PNR, `spatial` = SCOD; the paper's ablations) and `decoder.num_frames`
            is T.
        data: FHO data settings (`--data.root=...`).
        freeze_encoder: train only the decoder (a probe; the paper fine-tunes the encoder).
        steps, batch_size, grad_accum_steps: optimizer steps, clips per process and step, accumulation.
        lr: AdamW learning rate (paper: 3e-5); `encoder_lr` / `decoder_lr` override it per part.
        scheduler: `cosine` (to 0 over `steps`, after `warmup_steps`) or `constant`.
        mixed_precision: `auto` (bf16 on a GPU that has it, else fp16 on GPU, none on CPU), `no`, `fp16`,
            `bf16`.
        save_freq, log_freq, eval_freq: in optimizer steps; `eval_freq=0` validates once, at the end.
        keep_checkpoints: keep only the newest N checkpoints (each holds the model and its optimizer state,
            ~120 MB for EfficientNet-Lite0 with the decoder); 0 (default) keeps every one, as `lerobot-train`.
        eval_max_batches: cap on validation batches (default: the whole split).
        output_dir: run directory (default `outputs/tfd/<date>_<encoder>_<tasks>`); must be new unless
            `resume`.
        resume: continue the run in `output_dir` from its last checkpoint.
        push_to_hub, repo_id, private: publish the fine-tuned encoder.
    """

    encoder: str = "imagenet-efficientnet-lite0"
    encoder_weights: str | None = None
    decoder: FusionConfig = field(default_factory=FusionConfig)
    data: DataConfig = field(default_factory=DataConfig)
    freeze_encoder: bool = False
    steps: int = 2000
    batch_size: int = 8
    grad_accum_steps: int = 1
    lr: float = 3e-5
    encoder_lr: float | None = None
    decoder_lr: float | None = None
    weight_decay: float = 1e-4
    scheduler: str = "cosine"
    warmup_steps: int = 0
    grad_clip_norm: float = 1.0
    mixed_precision: str = "auto"
    seed: int = 1000
    log_freq: int = 20
    save_freq: int = 500
    keep_checkpoints: int = 0
    eval_freq: int = 0
    eval_max_batches: int | None = None
    output_dir: str | None = None
    resume: bool = False
    push_to_hub: bool = False
    repo_id: str | None = None
    private: bool | None = None
    wandb: WandbConfig = field(default_factory=WandbConfig)

    def __post_init__(self) -> None:
        check_weights_given(self.encoder, self.encoder_weights)
        if self.steps < 1 or self.batch_size < 1 or self.grad_accum_steps < 1:
            raise ValueError(
                f"`steps`, `batch_size`, `grad_accum_steps` must be >= 1 (got {self.steps}, "
                f"{self.batch_size}, {self.grad_accum_steps})"
            )
        if self.keep_checkpoints < 0:
            raise ValueError(f"`keep_checkpoints` must be >= 0 (0 keeps all), got {self.keep_checkpoints}")
        if self.scheduler not in ("cosine", "constant"):
            raise ValueError(f"`scheduler` must be 'cosine' or 'constant', got {self.scheduler!r}")
        if self.mixed_precision not in ("auto", "no", "fp16", "bf16"):
            raise ValueError(
                f"`mixed_precision` must be auto, no, fp16 or bf16; got {self.mixed_precision!r}"
            )
        if self.push_to_hub and not self.repo_id:
            raise ValueError("`push_to_hub=true` needs `--repo_id=<namespace>/<name>`")
        if self.output_dir is None:
            stamp = datetime.now().strftime("%Y-%m-%d/%H-%M-%S")
            self.output_dir = f"outputs/tfd/{stamp}_{Path(self.encoder).name}_{self.decoder.tasks}"

    # Fields that must agree between a run and its resumption (everything that shapes weights or data order).
    RESUME_KEYS = (
        "encoder",
        "encoder_weights",
        "decoder",
        "data",
        "freeze_encoder",
        "batch_size",
        "grad_accum_steps",
        "lr",
        "encoder_lr",
        "decoder_lr",
        "weight_decay",
        "scheduler",
        "warmup_steps",
        "seed",
    )


class NonFiniteLossError(RuntimeError):
    """A loss became NaN or infinite; the message names the step, the clips and the last good checkpoint."""


@dataclass
class Loaders:
    train_set: FHODataset
    val_set: FHODataset | None
    sampler: EpochSampler
    train: DataLoader
    val: DataLoader | None


def build_datasets(cfg: TrainConfig, image_size: int) -> tuple[FHODataset, FHODataset | None]:
    common = dict(
        num_frames=cfg.decoder.num_frames,
        image_size=image_size,
        tasks=cfg.decoder.active_tasks,
        source=cfg.data.source,
        skip_bad=cfg.data.skip_bad,
        classes=tuple(cfg.decoder.scod_classes),
        max_boxes=cfg.decoder.num_scod_tokens,
        seed=cfg.seed,
    )
    train = FHODataset(
        cfg.data.root,
        cfg.data.train_split,
        train=True,
        crop_scale=(cfg.data.crop_scale_min, 1.0),
        flip=cfg.data.flip,
        **common,
    )
    val = None
    if cfg.data.val_split:
        try:
            val = FHODataset(cfg.data.root, cfg.data.val_split, train=False, **common)
        except FileNotFoundError as e:
            logger.warning("no validation split: %s", e)
        except EmptySplitError as e:
            if not cfg.data.skip_bad:
                raise
            logger.warning(
                "%s\nTRAINING WITHOUT VALIDATION: %s (--data.skip_bad=true)\n%s", "!" * 100, e, "!" * 100
            )
    return train, val


def build_loaders(cfg: TrainConfig, image_size: int, rank: int = 0, processes: int = 1) -> Loaders:
    """The FHO datasets and their loaders: training in an order fixed by (seed, epoch) (Accelerate shards it);
    validation in file order, process `rank` taking every `processes`-th clip -- no clip padded in twice, so
    metrics are over the split exactly."""
    train_set, val_set = build_datasets(cfg, image_size)
    sampler = EpochSampler(len(train_set), cfg.seed)
    train = DataLoader(
        train_set,
        batch_size=cfg.batch_size,
        sampler=sampler,
        num_workers=cfg.data.num_workers,
        collate_fn=fho_collate,
        drop_last=True,
        generator=torch.Generator().manual_seed(cfg.seed),  # keeps DataLoader seeding off the global RNG
        persistent_workers=False,
        pin_memory=torch.cuda.is_available(),
    )
    val = None
    if val_set is not None:
        shard = Subset(val_set, range(rank, len(val_set), processes))
        val = DataLoader(
            shard, batch_size=cfg.batch_size, num_workers=cfg.data.num_workers, collate_fn=fho_collate
        )
    return Loaders(train_set, val_set, sampler, train, val)


def config_to_dict(cfg: TrainConfig) -> dict:
    return dataclasses.asdict(cfg)


def check_output_dir(out: Path, cfg: TrainConfig) -> Path | None:
    """The checkpoint to resume from (None for a new run); a clear error for a used directory or other
    settings."""
    if not cfg.resume:
        if out.exists() and any(out.iterdir()):
            raise FileExistsError(
                f"output directory {out} exists; pass --resume=true to continue it, or another --output_dir"
            )
        return None
    last = last_checkpoint(out)
    if last is None:
        raise FileNotFoundError(
            f"--resume=true but {out} has no checkpoint ({out / CHECKPOINTS / 'last'} is missing)"
        )
    check_same_settings(read_train_config(last), config_to_dict(cfg), TrainConfig.RESUME_KEYS, what=str(out))
    return last


# ---------------------------------------------------------------------------------------------- helpers
def lr_lambda(cfg: TrainConfig) -> Callable[[int], float]:
    def factor(step: int) -> float:
        if cfg.warmup_steps and step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        if cfg.scheduler == "constant":
            return 1.0
        progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
        return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))

    return factor


def make_adamw(params: Any, lr: float, weight_decay: float) -> torch.optim.AdamW:
    """AdamW with PyTorch's fused kernel where it exists (CPU and CUDA; ~3x faster steps on a CPU), else the
    default implementation -- the same arithmetic either way."""
    try:
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)


def mixed_precision(setting: str) -> str:
    if setting != "auto":
        return setting
    if not torch.cuda.is_available():
        return "no"
    return "bf16" if torch.cuda.is_bf16_supported() else "fp16"


def make_accelerator(cfg: TrainConfig) -> Accelerator:
    return Accelerator(
        mixed_precision=mixed_precision(cfg.mixed_precision),
        gradient_accumulation_steps=cfg.grad_accum_steps,
        # Masked tasks skip heads, so some parameters get no gradient in a step.
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)],
        step_scheduler_with_optimizer=False,
        # lets torchrun / accelerate launch run several CPU processes (gloo)
        cpu=not torch.cuda.is_available(),
    )


def build_trainable(cfg: TrainConfig, accelerator: Accelerator | None = None) -> Trainable:
    """The encoder (imported, frozen or not), the fusion model, its criterion, AdamW and the schedule.

    With several processes the criterion normalises the box losses by the boxes of all processes (DETR),
    summed through `accelerator`."""
    encoder = load_encoder(
        cfg.encoder, weights=cfg.encoder_weights, image_size=cfg.data.image_size, require_weights=True
    )
    if cfg.freeze_encoder:
        encoder.requires_grad_(False)
    model = TFDModel(encoder, cfg.decoder)
    processes = accelerator.num_processes if accelerator is not None else 1
    criterion = TFDCriterion(
        cfg.decoder,
        reduce_sum=(lambda t: accelerator.reduce(t, reduction="sum")) if processes > 1 else None,
        world_size=processes,
    )
    groups = model.parameter_groups()
    param_groups = [
        {"params": groups["decoder"] + list(criterion.parameters()), "lr": cfg.decoder_lr or cfg.lr}
    ]
    if groups["encoder"]:
        param_groups.append({"params": groups["encoder"], "lr": cfg.encoder_lr or cfg.lr})
    optimizer = make_adamw(param_groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(cfg))
    return Trainable(model, criterion, optimizer, scheduler)


@torch.no_grad()
def validate(
    model: TFDModel,
    loader: DataLoader,
    accelerator: Accelerator,
    cfg: TrainConfig,
    skips: SkipLog,
    baselines: FHOBaselines | None = None,
) -> tuple[dict[str, float], dict[str, dict[str, float]]]:
    """Perceptual metrics on the validation split: every process evaluates its own clips (`build_loaders`)
    with the unwrapped model (no collective inside the loop), then the per-sample results are gathered and
    merged. Unreadable clips (`--data.skip_bad`) are left out and counted in `skips`. With `baselines`, the
    trivial baselines are scored on the same clips (second result: {baseline: metrics}, and under
    "intervals" the bootstrap intervals of every metric and of the model's difference to each baseline)."""
    model = accelerator.unwrap_model(model)
    model.eval()
    metrics = {"model": FHOMetrics(cfg.decoder.scod_classes)}
    for i, batch in enumerate(loader):
        if cfg.eval_max_batches is not None and i >= cfg.eval_max_batches:
            break
        skips.add(batch["skipped"])
        if "frames" not in batch:
            continue
        out = model(*send_to_device((batch["frames"], batch["keyframe"]), accelerator.device))
        metrics["model"].update({k: v.float().cpu() for k, v in out.items()}, batch)
        if baselines is not None:
            for name, outputs in baselines.outputs(batch, cfg.decoder.num_frames).items():
                metrics.setdefault(name, FHOMetrics(cfg.decoder.scod_classes)).update(outputs, batch)
    model.train()
    merged: dict[str, FHOMetrics] = {}
    for part in gather_object([metrics]):
        for name, m in part.items():
            merged.setdefault(name, FHOMetrics(cfg.decoder.scod_classes)).merge(m)
    results: dict = {name: {k: float(v) for k, v in m.compute().items()} for name, m in merged.items()}
    if baselines is not None and accelerator.is_main_process:  # 95 % intervals, paired to the model's clips
        results["intervals"] = metric_intervals(merged, "model")
    return results.pop("model"), results


_HEADLINE = ("oscc_accuracy", "pnr_error_official_s", "scod_ap50")


def encoder_provenance(
    cfg: TrainConfig, train: FHODataset, step: int, sigmas: dict, val_metrics: dict
) -> dict:
    return {
        "method": "Task Fusion Decoder (lerobot-tfd-train)",
        "tasks": cfg.decoder.tasks,
        "data": str(cfg.data.root),
        "train_clips": train.counts(),
        "steps": step,
        "batch_size": cfg.batch_size,
        "lr": cfg.lr,
        "num_frames": cfg.decoder.num_frames,
        "base_encoder": cfg.encoder,
        "sigmas": {k: round(v, 4) for k, v in sigmas.items()},
        "validation": {
            k: round(v, 4) for k, v in val_metrics.items() if isinstance(v, float) and math.isfinite(v)
        },
        "date": datetime.now().strftime("%Y-%m-%d"),
    }


# ---------------------------------------------------------------------------------------------- one step
def train_step(
    trainable: Trainable, batch: dict, accelerator: Accelerator, cfg: TrainConfig, state: TrainState
) -> dict[str, float]:
    """One forward/backward (an optimizer step once `grad_accum_steps` batches are in), in the shape of
    LeRobot's `update_policy`: forward, non-finite check (on every process), backward, clip, step. Returns the
    loss terms.
    """
    model, criterion, optimizer = trainable.model, trainable.criterion, trainable.optimizer
    with accelerator.accumulate(model):
        outputs = model(batch["frames"], batch["keyframe"])
        loss, terms = criterion(outputs, batch)
        finite = accelerator.gather(torch.isfinite(loss.detach()).reshape(1).float())
        if not bool(finite.all()):
            values = {k: float(v.detach()) for k, v in terms.items()}
            raise NonFiniteLossError(
                f"step {state.step + 1}: non-finite loss ({values}) on clips {list(batch['clip_id'])}; "
                "weights were not updated. The last good checkpoint is "
                f"{state.last_checkpoint or 'none (no checkpoint was written yet)'}."
            )
        accelerator.backward(loss)
        if accelerator.sync_gradients and cfg.grad_clip_norm > 0:
            accelerator.clip_grad_norm_(
                list(model.parameters()) + list(criterion.parameters()), cfg.grad_clip_norm
            )
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
    return {"loss": float(loss.detach()), **{k: float(v.detach()) for k, v in terms.items()}}


def every_process_has_samples(accelerator: Accelerator, batch: dict) -> bool:
    """Whether the batch has a readable clip on every process (a collective when there are several)."""
    n = torch.tensor([batch["frames"].shape[0] if "frames" in batch else 0], device=accelerator.device)
    return bool(accelerator.gather(n).min() > 0)


def _wandb(cfg: TrainConfig, out: Path, main: bool) -> Any:
    if not (cfg.wandb.enable and main):
        return None
    import wandb  # an optional library, only for --wandb.enable=true

    return wandb.init(
        project=cfg.wandb.project,
        entity=cfg.wandb.entity,
        mode=cfg.wandb.mode,
        config=config_to_dict(cfg),
        dir=str(out),
        resume="allow",
    )


def finish(
    cfg: TrainConfig,
    out: Path,
    accelerator: Accelerator,
    trainable: Trainable,
    data: Loaders,
    state: TrainState,
    val_metrics: dict[str, float],
    val_baselines: dict[str, dict[str, float]],
) -> Path:
    """Checksums of every process's weights, the fine-tuned encoder (atomically), the summary, the push.
    `trainable` holds the plain modules."""
    model, criterion = trainable.model, trainable.criterion
    checksum = torch.stack([p.detach().double().sum() for p in model.parameters()]).sum().reshape(1)
    rank_checksums = accelerator.gather(checksum.to(accelerator.device)).cpu().tolist()
    skipped = SkipLog.report(state.skips.merged(accelerator))
    encoder_dir = out / "encoder"
    if not accelerator.is_main_process:
        return encoder_dir
    for split, reasons in skipped["unreadable_clips"].items():
        for reason, entry in reasons.items():
            logger.warning(
                "%s split: %d clips skipped (%s), e.g. %s", split, entry["clips"], reason, entry["ids"][:3]
            )
    if skipped["batches_without_readable_clips"]:
        empty = skipped["batches_without_readable_clips"]
        logger.warning("%d batches had no readable clip on some process and were skipped", empty)
    if len(set(rank_checksums)) > 1:  # DDP keeps every process's weights in step
        logger.error("processes ended with different weights: checksums %s", rank_checksums)
    sigmas = criterion.weighting.sigmas()
    encoder = model.encoder
    encoder.fine_tuning = encoder_provenance(cfg, data.train_set, state.step, sigmas, val_metrics)
    if val_baselines:  # what a model that ignores the frames scores on the same validation clips
        encoder.fine_tuning["validation_baselines"] = {
            f"{name}: {k}": round(v, 4)
            for name, values in val_baselines.items()
            if name != "intervals"
            for k, v in values.items()
            if k in _HEADLINE and math.isfinite(v)
        }
    with atomic_dir(encoder_dir, what="encoder") as tmp:
        encoder.save_pretrained(tmp)
    splits = (("train", data.train_set), ("val", data.val_set))
    summary = {
        "steps": state.step,
        "sigmas": sigmas,
        "validation": val_metrics,
        "validation_baselines": val_baselines,
        "history": state.history,
        "processes": accelerator.num_processes,
        "machine": machine(),
        "rank_checksums": rank_checksums,
        "train_counts": data.train_set.counts(),
        "val_counts": data.val_set.counts() if data.val_set is not None else None,
        "skipped_annotations": {
            split: {r.file: {"unit": r.unit, "kept": r.kept, "skipped": dict(r.skipped)} for r in ds.reports}
            for split, ds in splits
            if ds is not None
        },
        **skipped,
    }
    atomic_write_json(out / "train_summary.json", summary)
    logger.info("fine-tuned encoder saved to %s", encoder_dir)
    if cfg.push_to_hub:
        encoder.push_to_hub(cfg.repo_id, private=cfg.private, commit_message="TFD fine-tuned encoder")
        logger.info("encoder pushed to %s", cfg.repo_id)
    return encoder_dir


def epoch_batches(accelerator: Accelerator, loader: Any, dataset: FHODataset, state: TrainState) -> Any:
    """The batches of epoch `state.epoch` after the `state.batch_in_epoch` already consumed, in the order and
    with the augmentation fixed by (seed, epoch).

    The epoch is set on the prepared loader explicitly: Accelerate's loader sets its sampler's epoch from its
    own iteration counter at every `iter()`, and that counter only advances when an iteration runs to its end
    (the loop leaves epochs with `break`) -- and `skip_first_batches` copies it. Its `set_epoch` reaches the
    sampler, not the dataset, whose augmentation is seeded by (seed, epoch, index)."""
    if state.batch_in_epoch:
        loader = accelerator.skip_first_batches(loader, state.batch_in_epoch)
    loader.set_epoch(state.epoch)
    dataset.set_epoch(state.epoch)
    return loader


def checkpoint(
    out: Path, cfg: TrainConfig, accelerator: Accelerator, trainable: Trainable, state: TrainState
) -> None:
    """Every process waits while the main one writes `checkpoints/<step>/` (`save_checkpoint`)."""
    skipped = state.skips.merged(accelerator)
    accelerator.wait_for_everyone()
    if accelerator.is_main_process:
        plain = trainable.unwrapped(accelerator)
        state.last_checkpoint = save_checkpoint(
            out, state.step, plain, state.to_json(skipped), config_to_dict(cfg)
        )
        if cfg.keep_checkpoints:
            prune_checkpoints(out, cfg.keep_checkpoints)
    accelerator.wait_for_everyone()


# ---------------------------------------------------------------------------------------------- the loop
def run(cfg: TrainConfig) -> Path:
    """Train as configured; returns the directory of the saved fine-tuned encoder."""
    accelerator = make_accelerator(cfg)
    main = accelerator.is_main_process
    out = Path(cfg.output_dir)
    resume_from = check_output_dir(out, cfg)
    if main:
        clean_stale_in(out / CHECKPOINTS)  # checkpoints half-written by processes that were killed
    torch.manual_seed(cfg.seed)
    built = build_trainable(cfg, accelerator)
    data = build_loaders(
        cfg, built.model.encoder.image_size, accelerator.process_index, accelerator.num_processes
    )
    model, criterion, optimizer, train_loader = accelerator.prepare(
        built.model, built.criterion, built.optimizer, data.train
    )
    trainable = Trainable(model, criterion, optimizer, built.scheduler)
    plain = trainable.unwrapped(accelerator)
    # validation is sharded by build_loaders, not by Accelerate (which pads shards with repeated clips)
    val_loader = data.val
    batches_per_epoch = len(train_loader)  # per process, after sharding
    if batches_per_epoch < cfg.grad_accum_steps:
        raise ValueError(
            f"{cfg.data.root}: {len(data.train_set)} training clips give {batches_per_epoch} batches of "
            f"{cfg.batch_size} per process and epoch, fewer than grad_accum_steps={cfg.grad_accum_steps}; "
            "lower --batch_size"
        )
    state = TrainState()
    if resume_from is not None:
        state = TrainState.from_json(load_checkpoint(resume_from, plain), resume_from)
        logger.info(
            "resumed %s at step %d (epoch %d, batch %d)",
            resume_from,
            state.step,
            state.epoch,
            state.batch_in_epoch,
        )
    if main:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / "train_config.json", config_to_dict(cfg))
        counts = data.train_set.counts()
        logger.info(
            "training %s with TFD (%s) on %s: %s", cfg.encoder, cfg.decoder.tasks, cfg.data.root, counts
        )
    running = RunningLog(_wandb(cfg, out, main), main)
    bar = tqdm(total=cfg.steps, initial=state.step, desc="TFD fine-tuning", unit="step", disable=not main)
    val_metrics: dict[str, float] = {}
    val_baselines: dict[str, dict[str, float]] = {}
    model.train()
    while state.step < cfg.steps:
        for batch in epoch_batches(accelerator, train_loader, data.train_set, state):
            state.batch_in_epoch += 1
            state.skips.add(batch["skipped"])
            if cfg.data.skip_bad and not every_process_has_samples(accelerator, batch):
                state.skips.empty_batches += 1
                continue
            terms = train_step(trainable, batch, accelerator, cfg, state)
            running.add(terms, batch, accelerator.num_processes)
            if not accelerator.sync_gradients:
                continue
            trainable.scheduler.step()
            state.step += 1
            bar.update(1)
            is_log_step = state.step % cfg.log_freq == 0 or state.step == cfg.steps
            if is_log_step:
                running.log(state, plain.criterion, trainable.scheduler.get_last_lr()[0], bar)
            is_eval_step = val_loader is not None and 0 < cfg.eval_freq and state.step % cfg.eval_freq == 0
            if is_eval_step and state.step < cfg.steps:
                val_metrics, _ = validate(model, val_loader, accelerator, cfg, state.skips)
                state.history.append({"step": state.step, **{f"val_{k}": v for k, v in val_metrics.items()}})
                if main:
                    logger.info("validation at step %d: %s", state.step, val_metrics)
                    plot_learning_curves(state.history, out / CURVES_FILE, title=str(out))
            is_saving_step = state.step % cfg.save_freq == 0 or state.step == cfg.steps
            if is_saving_step:
                checkpoint(out, cfg, accelerator, trainable, state)
            if state.step >= cfg.steps or state.batch_in_epoch >= batches_per_epoch:
                break
        if state.batch_in_epoch >= batches_per_epoch:
            state.epoch, state.batch_in_epoch = state.epoch + 1, 0
    bar.close()
    if val_loader is not None:
        baselines = FHOBaselines.fit(data.train_set)
        val_metrics, val_baselines = validate(model, val_loader, accelerator, cfg, state.skips, baselines)
        state.history.append({"step": state.step, **{f"val_{k}": v for k, v in val_metrics.items()}})
        if main:
            logger.info("validation: %s", val_metrics)
    if main:
        plot_learning_curves(state.history, out / CURVES_FILE, title=str(out))
    encoder_dir = finish(cfg, out, accelerator, plain, data, state, val_metrics, val_baselines)
    if running.wandb_run:
        running.wandb_run.finish()
    accelerator.wait_for_everyone()
    accelerator.end_training()
    return encoder_dir


def main() -> None:
    """`lerobot-tfd-train` entry point (also `accelerate launch -m lerobot_tfd.train ...`)."""
    run_cli(TrainConfig, run, prog="lerobot-tfd-train")


if __name__ == "__main__":
    main()
