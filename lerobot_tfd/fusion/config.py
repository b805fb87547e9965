"""Configuration of the Task Fusion Decoder, its adapters and its losses -- with the answers to the questions
the paper leaves open (shared/reference "Decisions left open"):

1. Depth and width: 4 post-norm layers of DETR's width -- d_model 256, 8 heads, FFN 1024, dropout 0.1 --
   instead of the authors' prototype (6 layers of 768 / 12 heads / FFN 2048, for 2 tokens). TFD's SCOD half
   *is* a DETR decoder; the width keeps the decoder small next to every encoder, and the depth keeps a fusion
   step within 15 % of the encoder with a linear head even where the encoder is cheapest (ResNet-18 at 112 px
   on a 2-core CPU: 6 layers cost 14-17 % there, 4 layers ~10 %; `benchmarks/fusion_step.py`). The
   prototype: `--decoder.num_layers=6 --decoder.d_model=768 --decoder.num_heads=12` and
   `--decoder.dim_feedforward=2048`.
2. `h_t` for image encoders: one global token per frame (ResNet: avg-pooled layer4, ViT: CLS), projected to
   d_model, with a *learned* temporal position embedding of T entries (appendix: "a learnable time positional
   encoding"). For the TimeSformer the appendix uses the single clip CLS token (`video_h_t="cls"`);
   `"cls+frames"` adds the per-frame tokens of the joint pass.
3. Keyframe for `h_s`: the annotated frame of a SCOD sample (Ego4D's SCOD gives it as an input), and the
   middle frame T // 2 of every OSCC/PNR clip, positive or not, in training as at inference
   (`lerobot_tfd.data.contract.default_keyframe`). Until 2026-12-24 positives had their labelled PNR frame
   there, in validation too: a leak of both answers (the PNR frame's features, and "keyframe off the middle"
   = a state change). The encoders trained with it had not learned to use it (re-scored with the middle
   keyframe, every metric moved by at most 0.002; benchmarks/results/tfd_budget_2026-12-24).
4. Mixing OSCC/PNR and SCOD data: one shuffled stream of both clip sets; every sample carries per-task masks
   and each loss averages over the samples labelled for it (`TFDCriterion`).
5. SCOD classes: hand and object-of-change (+ no-object); left and right hand merged because flip augmentation
   swaps them. DETR / Ego4D DETR weights: matching costs class 1, L1 5, GIoU 2; losses CE 1 (no-object 0.1),
   L1 5, GIoU 2.
6. Fine-tuned layers: the whole encoder (the paper fine-tunes it end to end); `--freeze_encoder` for probes.
7. ResNet: two post-norm transformer encoder layers over the projected layer4 map (appendix: "two layers of
   transformer encoder").
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot_tfd.data.contract import MAX_BOXES, SCOD_CLASSES

TASK_SETS = {"all": ("oscc", "pnr", "scod"), "time": ("oscc", "pnr"), "spatial": ("scod",)}


@dataclass
class FusionConfig:
    """Decoder, adapter and loss settings (see the module docstring for why each default is what it is).

    Args:
        tasks: `all` (OSCC + PNR + SCOD), `time` (OSCC + PNR) or `spatial` (SCOD): the paper's ablations.
            Tokens, adapters, heads and losses of unused tasks are not built.
        num_frames: T, frames per clip (the PNR head predicts over T frames).
        d_model, num_heads, num_layers, dim_feedforward, dropout, norm_first: the decoder.
        num_scod_tokens: SCOD task tokens (z3..z10), i.e. the most boxes a keyframe may have.
        scod_classes: SCOD class names (a no-object class is added).
        resnet_adapter_layers: transformer encoder layers over a ResNet's layer4 map before `h_s`.
        video_h_t: TimeSformer only -- `cls` (the paper) or `cls+frames`.
        cost_class, cost_bbox, cost_giou: Hungarian matching costs.
        loss_ce, loss_bbox, loss_giou: SCOD loss term weights; `no_object_weight` down-weights no-object in
            CE.
        init_log_var: initial s_i = log(sigma_i^2) of the uncertainty weighting (0: sigma 1).
        oscc_weight, pnr_weight, scod_weight: fixed multipliers w_i on each task loss inside the uncertainty
            weighting, 0.5 exp(-s_i) w_i L_i + 0.5 s_i (1: the paper). Where the s_i have time to reach their
            optimum (s_i = log(w_i L_i)) a constant w_i is absorbed by them; on short budgets, where they stay
            near their start (sigmas 0.89-1.08 after 1500 steps at 3e-4 here), w_i sets the tasks' shares of
            the gradient -- e.g. SCOD's loss is 3-5x PNR's on the simulated clips and takes most of it.
        aux_loss: DETR's auxiliary decoding losses. While training, the decoder also applies the SCOD heads
            after each of its first `num_layers - 1` layers (`aux_outputs`); each layer is matched on its own
            and its CE / L1 / GIoU, weighted as the last layer's, join the SCOD task loss (logged as
            `scod_ce_<i>`, `scod_l1_<i>`, `scod_giou_<i>`). Off by default: the paper trains on the last
            layer only.
    """

    tasks: str = "all"
    num_frames: int = 16
    d_model: int = 256
    num_heads: int = 8
    num_layers: int = 4
    dim_feedforward: int = 1024
    dropout: float = 0.1
    norm_first: bool = False
    num_scod_tokens: int = MAX_BOXES
    scod_classes: list[str] = field(default_factory=lambda: list(SCOD_CLASSES))
    resnet_adapter_layers: int = 2
    video_h_t: str = "cls"
    cost_class: float = 1.0
    cost_bbox: float = 5.0
    cost_giou: float = 2.0
    loss_ce: float = 1.0
    loss_bbox: float = 5.0
    loss_giou: float = 2.0
    no_object_weight: float = 0.1
    init_log_var: float = 0.0
    oscc_weight: float = 1.0
    pnr_weight: float = 1.0
    scod_weight: float = 1.0
    aux_loss: bool = False

    def __post_init__(self) -> None:
        if self.tasks not in TASK_SETS:
            raise ValueError(f"`tasks` must be one of {list(TASK_SETS)}, got {self.tasks!r}")
        if self.num_frames < 1:
            raise ValueError(f"`num_frames` must be >= 1, got {self.num_frames}")
        if self.d_model % self.num_heads:
            raise ValueError(
                f"`d_model` ({self.d_model}) must be divisible by `num_heads` ({self.num_heads})"
            )
        if self.num_layers < 1:
            raise ValueError(f"`num_layers` must be >= 1, got {self.num_layers}")
        if self.video_h_t not in ("cls", "cls+frames"):
            raise ValueError(f"`video_h_t` must be 'cls' or 'cls+frames', got {self.video_h_t!r}")
        if not self.scod_classes:
            raise ValueError("`scod_classes` must name at least one class")
        for task in ("oscc", "pnr", "scod"):
            weight = getattr(self, f"{task}_weight")
            if not weight > 0:  # also refuses NaN
                raise ValueError(f"`{task}_weight` must be > 0, got {weight}")
        if self.cost_class == self.cost_bbox == self.cost_giou == 0:
            raise ValueError("the matching costs `cost_class`, `cost_bbox`, `cost_giou` cannot all be 0")

    @property
    def active_tasks(self) -> tuple[str, ...]:
        return TASK_SETS[self.tasks]

    @property
    def task_weights(self) -> dict[str, float]:
        """w_i of the active tasks (`oscc_weight`, `pnr_weight`, `scod_weight`)."""
        return {t: float(getattr(self, f"{t}_weight")) for t in self.active_tasks}

    @property
    def uses_time(self) -> bool:
        return self.tasks in ("all", "time")

    @property
    def uses_space(self) -> bool:
        return self.tasks in ("all", "spatial")

    @property
    def num_classes(self) -> int:
        return len(self.scod_classes)
