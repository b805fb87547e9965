"""`lerobot-tfd-train`: fine-tune a visual encoder with the Task Fusion Decoder on FHO clips.

    lerobot-tfd-train --encoder=r3m-resnet18 --data.root=data/sim_fho --tasks=all --steps=2000 --batch_size=8
    accelerate launch --num_processes=4 -m lerobot_tfd.train --encoder=egovlp-timesformer \\
        --encoder_weights=egovlp.pth --data.root=/data/ego4d/v1 --batch_size=16 --steps=60000

One readable loop (nanoGPT's shape) on HF Accelerate, so the same command runs on a CPU, a GPU, or several
GPUs and machines. Each step: a batch of contract samples (`lerobot_tfd.data.contract`) -> `TFDModel` ->
`TFDCriterion` (OSCC CE, PNR KL, SCOD set loss, uncertainty-weighted) -> backward -> clip -> AdamW ->
schedule. Checkpoints (`output_dir/checkpoints/<step>/`, `last` -> newest) are written atomically and hold
everything a resumed run needs to continue exactly: weights (safetensors), optimizer, scheduler, RNG states
and the position in the data. At the end the fine-tuned encoder -- the decoder dropped -- is saved as a
`TFDEncoder` in `output_dir/encoder/` with a model card, and optionally pushed to the Hub.
"""

# No `from __future__ import annotations`: LeRobot's `parser.wrap` reads the config class off `train`'s annotation.

import dataclasses
import json
import logging
import math
import os
import shutil
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch.utils.data import DataLoader, Sampler
from tqdm import tqdm

from lerobot_tfd.data.fho_dataset import FHODataset, fho_collate
from lerobot_tfd.data.metrics import FHOMetrics
from lerobot_tfd.encoders import load_encoder
from lerobot_tfd.fusion import FusionConfig, TFDCriterion, TFDModel

logger = logging.getLogger("lerobot_tfd.train")

CHECKPOINTS = "checkpoints"
LAST = "last"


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
        encoder: backbone name, saved TFDEncoder directory or Hub id.
        encoder_weights: original R3M / MVP / EgoVLP checkpoint to import into the backbone.
        tasks: `all`, `time` (OSCC + PNR) or `spatial` (SCOD).
        decoder: Task Fusion Decoder settings (`--decoder.num_layers=...`); `decoder.num_frames` is T.
        data: FHO data settings (`--data.root=...`).
        freeze_encoder: train only the decoder (a probe; the paper fine-tunes the encoder).
        steps, batch_size, grad_accum_steps: optimizer steps, clips per process and step, accumulation.
        lr: AdamW learning rate (paper: 3e-5); `encoder_lr` / `decoder_lr` override it per part.
        scheduler: `cosine` (to 0 over `steps`, after `warmup_steps`) or `constant`.
        mixed_precision: `auto` (bf16 on a GPU that has it, else fp16 on GPU, none on CPU), `no`, `fp16`, `bf16`.
        save_freq, log_freq, eval_freq: in optimizer steps; `eval_freq=0` validates once, at the end.
        eval_max_batches: cap on validation batches (default: the whole split).
        output_dir: run directory (default `outputs/tfd/<date>_<encoder>_<tasks>`); must be new unless `resume`.
        resume: continue the run in `output_dir` from its last checkpoint.
        push_to_hub, repo_id, private: publish the fine-tuned encoder.
    """

    encoder: str = "r3m-resnet18"
    encoder_weights: str | None = None
    tasks: str = "all"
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
    eval_freq: int = 0
    eval_max_batches: int | None = None
    output_dir: str | None = None
    resume: bool = False
    push_to_hub: bool = False
    repo_id: str | None = None
    private: bool | None = None
    wandb: WandbConfig = field(default_factory=WandbConfig)

    def __post_init__(self) -> None:
        self.decoder.tasks = self.tasks
        self.decoder.__post_init__()
        if self.steps < 1 or self.batch_size < 1 or self.grad_accum_steps < 1:
            raise ValueError(
                f"`steps`, `batch_size`, `grad_accum_steps` must be >= 1 (got {self.steps}, "
                f"{self.batch_size}, {self.grad_accum_steps})"
            )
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
            self.output_dir = f"outputs/tfd/{stamp}_{Path(self.encoder).name}_{self.tasks}"

    # Fields that must agree between a run and its resumption (everything that shapes weights or data order).
    RESUME_KEYS = (
        "encoder",
        "encoder_weights",
        "tasks",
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


# ---------------------------------------------------------------------------------------------- data order
class EpochSampler(Sampler[int]):
    """A permutation of the dataset fixed by (seed, epoch), so a resumed run replays the same order."""

    def __init__(self, size: int, seed: int) -> None:
        self.size, self.seed, self.epoch = size, seed, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __iter__(self) -> Iterator[int]:
        gen = torch.Generator().manual_seed(self.seed * 100_003 + self.epoch)
        return iter(torch.randperm(self.size, generator=gen).tolist())

    def __len__(self) -> int:
        return self.size


def build_datasets(cfg: TrainConfig, image_size: int) -> tuple[FHODataset, FHODataset | None]:
    tasks = cfg.decoder.active_tasks
    common = dict(
        num_frames=cfg.decoder.num_frames,
        image_size=image_size,
        tasks=tasks,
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
    return train, val


# ---------------------------------------------------------------------------------------------- checkpoints
def _atomic_dir(final: Path) -> Path:
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    return tmp


def _commit_dir(tmp: Path, final: Path) -> None:
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)


def save_checkpoint(
    out: Path,
    step: int,
    model: TFDModel,
    criterion: TFDCriterion,
    optimizer: torch.optim.Optimizer,
    scheduler: Any,
    state: dict,
    cfg: TrainConfig,
) -> Path:
    """Write `checkpoints/<step>/` atomically, then point `checkpoints/last` at it."""
    ckpts = out / CHECKPOINTS
    final = ckpts / f"{step:06d}"
    tmp = _atomic_dir(final)
    weights = {f"model.{k}": v.contiguous() for k, v in model.state_dict().items()}
    weights |= {f"criterion.{k}": v.contiguous() for k, v in criterion.state_dict().items()}
    save_file(weights, str(tmp / "model.safetensors"))
    torch.save(optimizer.state_dict(), tmp / "optimizer.pt")
    (tmp / "scheduler.json").write_text(json.dumps(scheduler.state_dict()))
    rng = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        rng |= {f"cuda_{i}": s for i, s in enumerate(torch.cuda.get_rng_state_all())}
    save_file(rng, str(tmp / "rng_state.safetensors"))
    (tmp / "training_state.json").write_text(json.dumps({**state, "step": step}, indent=2))
    (tmp / "train_config.json").write_text(json.dumps(config_to_dict(cfg), indent=2))
    _commit_dir(tmp, final)
    link_tmp = ckpts / f".{LAST}.tmp"
    link_tmp.unlink(missing_ok=True)
    link_tmp.symlink_to(final.name)
    os.replace(link_tmp, ckpts / LAST)
    return final


def load_checkpoint(
    path: Path, model: TFDModel, criterion: TFDCriterion, optimizer: torch.optim.Optimizer, scheduler: Any
) -> dict:
    weights = load_file(str(path / "model.safetensors"))
    model.load_state_dict({k[6:]: v for k, v in weights.items() if k.startswith("model.")}, strict=True)
    criterion.load_state_dict(
        {k[10:]: v for k, v in weights.items() if k.startswith("criterion.")}, strict=True
    )
    optimizer.load_state_dict(torch.load(path / "optimizer.pt", weights_only=True, map_location="cpu"))
    scheduler.load_state_dict(json.loads((path / "scheduler.json").read_text()))
    rng = load_file(str(path / "rng_state.safetensors"))
    torch.set_rng_state(rng["torch"])
    if torch.cuda.is_available() and "cuda_0" in rng:
        torch.cuda.set_rng_state_all([rng[f"cuda_{i}"] for i in range(torch.cuda.device_count())])
    return json.loads((path / "training_state.json").read_text())


def config_to_dict(cfg: TrainConfig) -> dict:
    return dataclasses.asdict(cfg)


def check_resumable(out: Path, cfg: TrainConfig) -> Path:
    last = out / CHECKPOINTS / LAST
    if not last.exists():
        raise FileNotFoundError(f"--resume=true but {out} has no checkpoint ({last} is missing)")
    saved = json.loads((last / "train_config.json").read_text())
    now = config_to_dict(cfg)
    differ = [k for k in TrainConfig.RESUME_KEYS if saved.get(k) != now.get(k)]
    if differ:
        diff = "; ".join(f"{k}: saved {saved.get(k)!r}, now {now.get(k)!r}" for k in differ)
        raise ValueError(f"cannot resume {out}: settings differ from the interrupted run ({diff})")
    return last.resolve()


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


@torch.no_grad()
def validate(model: TFDModel, loader: DataLoader, accelerator: Any, cfg: TrainConfig) -> dict[str, float]:
    """Perceptual metrics on the validation split (every process evaluates its shard; results are gathered)."""
    model.eval()
    metrics = FHOMetrics(cfg.decoder.scod_classes)
    for i, batch in enumerate(loader):
        if cfg.eval_max_batches is not None and i >= cfg.eval_max_batches:
            break
        out = model(batch["frames"], batch["keyframe"])
        out, batch = accelerator.gather_for_metrics((out, {k: v for k, v in batch.items() if k != "clip_id"}))
        metrics.update({k: v.float().cpu() for k, v in out.items()}, batch)
    model.train()
    return {k: float(v) for k, v in metrics.compute().items()}


def encoder_provenance(
    cfg: TrainConfig, train: FHODataset, step: int, sigmas: dict, val_metrics: dict
) -> dict:
    return {
        "method": "Task Fusion Decoder (lerobot-tfd-train)",
        "tasks": cfg.tasks,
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


# ---------------------------------------------------------------------------------------------- the loop
def run(cfg: TrainConfig) -> Path:
    """Train as configured; returns the directory of the saved fine-tuned encoder."""
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

    accelerator = Accelerator(
        mixed_precision=mixed_precision(cfg.mixed_precision),
        gradient_accumulation_steps=cfg.grad_accum_steps,
        kwargs_handlers=[
            DistributedDataParallelKwargs(find_unused_parameters=True)
        ],  # masked tasks skip heads
        step_scheduler_with_optimizer=False,
        cpu=not torch.cuda.is_available(),  # lets torchrun / accelerate launch run several CPU processes (gloo)
    )
    main = accelerator.is_main_process
    out = Path(cfg.output_dir)
    if out.exists() and not cfg.resume and any(out.iterdir()):
        raise FileExistsError(
            f"output directory {out} exists; pass --resume=true to continue it, or another --output_dir"
        )
    resume_from = check_resumable(out, cfg) if cfg.resume else None
    torch.manual_seed(cfg.seed)

    # -- model
    encoder = load_encoder(cfg.encoder, weights=cfg.encoder_weights, image_size=cfg.data.image_size)
    if cfg.freeze_encoder:
        encoder.requires_grad_(False)
    model = TFDModel(encoder, cfg.decoder)
    criterion = TFDCriterion(cfg.decoder)
    groups = model.parameter_groups()
    param_groups = [
        {"params": groups["decoder"] + list(criterion.parameters()), "lr": cfg.decoder_lr or cfg.lr}
    ]
    if groups["encoder"]:
        param_groups.append({"params": groups["encoder"], "lr": cfg.encoder_lr or cfg.lr})
    optimizer = make_adamw(param_groups, lr=cfg.lr, weight_decay=cfg.weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda(cfg))

    # -- data
    train_set, val_set = build_datasets(cfg, encoder.image_size)
    sampler = EpochSampler(len(train_set), cfg.seed)
    loader_gen = torch.Generator().manual_seed(cfg.seed)  # keeps DataLoader seeding off the global RNG
    train_loader = DataLoader(
        train_set,
        batch_size=cfg.batch_size,
        sampler=sampler,
        num_workers=cfg.data.num_workers,
        collate_fn=fho_collate,
        drop_last=True,
        generator=loader_gen,
        persistent_workers=False,
        pin_memory=torch.cuda.is_available(),
    )
    val_loader = (
        DataLoader(
            val_set,
            batch_size=cfg.batch_size,
            shuffle=False,
            num_workers=cfg.data.num_workers,
            collate_fn=fho_collate,
        )
        if val_set is not None
        else None
    )
    model, criterion, optimizer, train_loader = accelerator.prepare(model, criterion, optimizer, train_loader)
    batches_per_epoch = len(train_loader)  # per process, after sharding
    if batches_per_epoch < cfg.grad_accum_steps:
        raise ValueError(
            f"{cfg.data.root}: {len(train_set)} training clips give {batches_per_epoch} batches of {cfg.batch_size} per "
            f"process and epoch, fewer than grad_accum_steps={cfg.grad_accum_steps}; lower --batch_size"
        )
    if val_loader is not None:
        val_loader = accelerator.prepare(val_loader)
    unwrapped = accelerator.unwrap_model(model)
    unwrapped_criterion = accelerator.unwrap_model(criterion)

    step, epoch, batch_in_epoch = 0, 0, 0
    history: list[dict] = []
    if resume_from is not None:
        state = load_checkpoint(resume_from, unwrapped, unwrapped_criterion, optimizer, scheduler)
        step, epoch, batch_in_epoch, history = (
            state["step"],
            state["epoch"],
            state["batch_in_epoch"],
            state["history"],
        )
        logger.info("resumed %s at step %d (epoch %d, batch %d)", resume_from, step, epoch, batch_in_epoch)
    if main:
        out.mkdir(parents=True, exist_ok=True)
        (out / "train_config.json").write_text(json.dumps(config_to_dict(cfg), indent=2))
        logger.info(
            "training %s with TFD (%s) on %s: %s", cfg.encoder, cfg.tasks, cfg.data.root, train_set.counts()
        )

    wandb_run = None
    if cfg.wandb.enable and main:
        import wandb

        wandb_run = wandb.init(
            project=cfg.wandb.project,
            entity=cfg.wandb.entity,
            mode=cfg.wandb.mode,
            config=config_to_dict(cfg),
            dir=str(out),
            resume="allow",
        )

    bar = tqdm(total=cfg.steps, initial=step, desc="TFD fine-tuning", unit="step", disable=not main)
    running: dict[str, float] = defaultdict(float)
    counted, t_last, clips_since, skipped_unreadable = 0, time.perf_counter(), 0, 0
    last_ckpt = resume_from
    val_metrics: dict[str, float] = {}
    model.train()
    while step < cfg.steps:
        sampler.set_epoch(epoch)
        train_set.set_epoch(epoch)
        epoch_loader = (
            accelerator.skip_first_batches(train_loader, batch_in_epoch) if batch_in_epoch else train_loader
        )
        for batch in epoch_loader:
            batch_in_epoch += 1
            with accelerator.accumulate(model):
                outputs = model(batch["frames"], batch["keyframe"])
                loss, terms = criterion(outputs, batch)
                finite = accelerator.gather(torch.isfinite(loss.detach()).reshape(1).float())
                if not bool(finite.all()):
                    raise NonFiniteLossError(
                        f"step {step + 1}: non-finite loss ({ {k: float(v.detach()) for k, v in terms.items()} }) on clips "
                        f"{list(batch['clip_id'])}; weights were not updated. The last good checkpoint is "
                        f"{last_ckpt or 'none (no checkpoint was written yet)'}."
                    )
                accelerator.backward(loss)
                if accelerator.sync_gradients and cfg.grad_clip_norm > 0:
                    accelerator.clip_grad_norm_(
                        list(model.parameters()) + list(criterion.parameters()), cfg.grad_clip_norm
                    )
                optimizer.step()
                optimizer.zero_grad(set_to_none=True)
            skipped_unreadable += int(batch["meta"]["skipped_unreadable"].sum())
            for k, v in terms.items():
                running[k] += float(v.detach())
            running["loss"] += float(loss.detach())
            counted += 1
            clips_since += batch["frames"].shape[0] * accelerator.num_processes
            if not accelerator.sync_gradients:
                continue
            scheduler.step()
            step += 1
            bar.update(1)
            is_log_step = step % cfg.log_freq == 0 or step == cfg.steps
            if is_log_step:
                now = time.perf_counter()
                log = {k: v / counted for k, v in running.items()}
                log |= {f"sigma_{k}": v for k, v in unwrapped_criterion.weighting.sigmas().items()}
                log |= {
                    "lr": scheduler.get_last_lr()[0],
                    "clips_per_s": clips_since / max(now - t_last, 1e-9),
                }
                history.append({"step": step, **{k: round(v, 6) for k, v in log.items()}})
                if main:
                    bar.set_postfix(loss=f"{log['loss']:.3f}")
                    logger.info("step %d %s", step, " ".join(f"{k}:{v:.4g}" for k, v in log.items()))
                    if wandb_run:
                        wandb_run.log(log, step=step)
                running.clear()
                counted, t_last, clips_since = 0, now, 0
            is_eval_step = (
                val_loader is not None
                and cfg.eval_freq > 0
                and step % cfg.eval_freq == 0
                and step < cfg.steps
            )
            if is_eval_step:
                val_metrics = validate(model, val_loader, accelerator, cfg)
                history.append({"step": step, **{f"val_{k}": v for k, v in val_metrics.items()}})
                if main:
                    logger.info("validation at step %d: %s", step, val_metrics)
            is_saving_step = step % cfg.save_freq == 0 or step == cfg.steps
            if is_saving_step:
                accelerator.wait_for_everyone()
                if main:
                    state = {
                        "epoch": epoch,
                        "batch_in_epoch": batch_in_epoch,
                        "history": history,
                        "sigmas": unwrapped_criterion.weighting.sigmas(),
                        "encoder_args": unwrapped.encoder.constructor_args(),
                    }
                    last_ckpt = save_checkpoint(
                        out, step, unwrapped, unwrapped_criterion, optimizer, scheduler, state, cfg
                    )
                accelerator.wait_for_everyone()
            if step >= cfg.steps:
                break
            if batch_in_epoch >= batches_per_epoch:
                break
        if batch_in_epoch >= batches_per_epoch:
            epoch, batch_in_epoch = epoch + 1, 0
    bar.close()

    if val_loader is not None:
        val_metrics = validate(model, val_loader, accelerator, cfg)
        if main:
            logger.info("validation: %s", val_metrics)
    # Every process must end with the same weights (DDP keeps them in step); record it.
    checksum = torch.stack([p.detach().double().sum() for p in unwrapped.parameters()]).sum().reshape(1)
    rank_checksums = accelerator.gather(checksum.to(accelerator.device)).cpu().tolist()
    skipped_total = int(
        accelerator.gather(torch.tensor([skipped_unreadable], device=accelerator.device)).sum()
    )
    if skipped_total and main:
        logger.warning(
            "%d training clips had unreadable frames and were replaced by the next readable one",
            skipped_total,
        )
    encoder_dir = out / "encoder"
    if main:
        if len(set(rank_checksums)) > 1:
            logger.error("processes ended with different weights: checksums %s", rank_checksums)
        sigmas = unwrapped_criterion.weighting.sigmas()
        encoder = unwrapped.encoder
        encoder.fine_tuning = encoder_provenance(cfg, train_set, step, sigmas, val_metrics)
        tmp = _atomic_dir(encoder_dir)
        encoder.save_pretrained(tmp)
        _commit_dir(tmp, encoder_dir)
        summary = {
            "steps": step,
            "sigmas": sigmas,
            "validation": val_metrics,
            "history": history,
            "processes": accelerator.num_processes,
            "rank_checksums": rank_checksums,
            "train_counts": train_set.counts(),
            "skipped": {r.file: dict(r.skipped) for r in train_set.reports},
            "skipped_unreadable_clips": skipped_total,
        }
        (out / "train_summary.json").write_text(json.dumps(summary, indent=2))
        logger.info("fine-tuned encoder saved to %s", encoder_dir)
        if cfg.push_to_hub:
            encoder.push_to_hub(cfg.repo_id, private=cfg.private, commit_message="TFD fine-tuned encoder")
            logger.info("encoder pushed to %s", cfg.repo_id)
        if wandb_run:
            wandb_run.finish()
    accelerator.wait_for_everyone()
    accelerator.end_training()
    return encoder_dir


def _parse_and_run() -> None:
    from lerobot.configs import parser

    @parser.wrap()
    def train(cfg: TrainConfig) -> None:
        run(cfg)

    train()


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(asctime)s %(name)s: %(message)s")
    _parse_and_run()


if __name__ == "__main__":
    main()
