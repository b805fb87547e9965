"""The TFD losses (paper Sec. 3.2) and their uncertainty weighting (Eq. 5), shaped as DETR's `SetCriterion`.

* OSCC (`loss_oscc`): cross-entropy over 2 classes.
* PNR (`loss_pnr`): KL(D_pnr || softmax(logits)) over the T frames, with D_pnr one-hot at the PNR frame and
  uniform 1/T for clips without a state change (the paper; Ego4D / EgoVLP instead mask PNR to positives).
* SCOD: DETR's set loss. Hungarian matching (`HungarianMatcher`), then `loss_labels` -- CE over all SCOD
  tokens, unmatched ones -> no-object, weighted `no_object_weight` -- and `loss_boxes` -- L1 and GIoU on the
  matched pairs, summed and divided by `num_boxes`. The task loss is
  `scod = loss_ce * scod_ce + loss_bbox * scod_l1 + loss_giou * scod_giou` (`FusionConfig` weights), plus the
  same sum for every earlier decoder layer when the outputs carry `aux_outputs` (`FusionConfig.aux_loss`).
* `num_boxes`: the target boxes of the batch's SCOD samples. With several processes (`reduce_sum`), as in
  DETR, their sum over the processes divided by the world size, then clamped at 1; so the L1 / GIoU terms
  averaged over the processes (what DDP's gradient averaging does) equal those of one process on the joined
  batch. CE, OSCC and PNR are per-process means, as in DETR.
* Total: sum_i 0.5 * exp(-s_i) * w_i * L_i + 0.5 * s_i with learned s_i = log sigma_i^2 (Kendall et al.
  2018; equal to Eq. 5's 1/(2 sigma^2) L + log sigma) and fixed task weights w_i (`FusionConfig.oscc_weight`,
  ...; 1, the paper, by default).

Every term is averaged over the samples labelled for it (`oscc_mask`, `pnr_mask`, `scod_mask`), so a batch may
mix OSCC/PNR clips and SCOD frames. A task with no labelled sample in the batch drops out of that step's sum;
a batch with none at all is an error. Boxes are not checked here: the data contract validates them where
samples are made and batched (`lerobot_tfd.data.contract.check_boxes`).

`TFDCriterion.forward` returns (total, terms); the terms dict holds, for the tasks labelled in the batch:

    oscc, pnr, scod                     the task losses L_i, before the weights and the uncertainty weighting
    scod_ce, scod_l1, scod_giou         the SCOD parts of the last decoder layer, unweighted
    scod_ce_<i>, scod_l1_<i>, ...       the same for decoder layer i (0-based), with `aux_outputs`
    weighted_oscc, weighted_pnr, ...    each task's share 0.5 * exp(-s_i) * w_i * L_i + 0.5 * s_i; they sum
                                        to total
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchvision.ops import box_convert, generalized_box_iou

from lerobot_tfd.fusion.config import FusionConfig
from lerobot_tfd.fusion.matcher import HungarianMatcher

Matches = list[tuple[Tensor, Tensor]]


class UncertaintyWeighting(nn.Module):
    """Learned log-variances s_i, one per task: total = sum_i 0.5 exp(-s_i) w_i L_i + 0.5 s_i, with fixed
    task weights w_i (default 1: the paper's Eq. 5)."""

    def __init__(
        self, tasks: tuple[str, ...], init: float = 0.0, weights: dict[str, float] | None = None
    ) -> None:
        super().__init__()
        self.log_vars = nn.ParameterDict({t: nn.Parameter(torch.tensor(float(init))) for t in tasks})
        self.weights = {t: float((weights or {}).get(t, 1.0)) for t in tasks}

    def contributions(self, losses: dict[str, Tensor]) -> dict[str, Tensor]:
        """Each task's term 0.5 exp(-s_i) w_i L_i + 0.5 s_i, by task."""
        return {
            t: 0.5 * torch.exp(-self.log_vars[t]) * self.weights[t] * loss + 0.5 * self.log_vars[t]
            for t, loss in losses.items()
        }

    def forward(self, losses: dict[str, Tensor]) -> Tensor:
        return torch.stack(list(self.contributions(losses).values())).sum()

    def sigmas(self) -> dict[str, float]:
        """sigma_i = exp(s_i / 2), for logs and model cards (reviewer 2 asked for them)."""
        return {t: float(torch.exp(0.5 * s.detach())) for t, s in self.log_vars.items()}


def _masked(batch: dict, key: str, device: torch.device) -> Tensor:
    return batch[key].to(device).bool().reshape(-1)


def matched_index(matches: Matches, device: torch.device) -> tuple[Tensor, Tensor]:
    """(sample index, token index) of every matched prediction, to index (B, Q, ...) outputs (DETR's
    `_get_src_permutation_idx`)."""
    sample = torch.cat([torch.full_like(src, i) for i, (src, _) in enumerate(matches)])
    token = torch.cat([src for src, _ in matches])
    return sample.to(device), token.to(device)


def matched_targets(targets: list[dict[str, Tensor]], matches: Matches, key: str) -> Tensor:
    """The `key` entries (`labels` or `boxes`) of the matched targets, in the order of `matched_index`."""
    return torch.cat([t[key][j.to(t[key].device)] for t, (_, j) in zip(targets, matches, strict=True)])


class TFDCriterion(nn.Module):
    """OSCC, PNR and SCOD losses of the active tasks, and their uncertainty-weighted sum (module docstring).

    Args:
        cfg: the tasks, matching costs, loss weights and initial log-variances.
        reduce_sum: sums a tensor over all processes and returns the sum on every process, e.g.
            `lambda t: accelerator.reduce(t, reduction="sum")`; None for a single process. It is a collective:
            `forward` calls it once per call on every process, whether or not its batch has a SCOD sample
            (tasks with SCOD only), so every process must call `forward` every step.
        world_size: the number of processes `reduce_sum` sums over (`accelerator.num_processes`).
    """

    def __init__(
        self,
        cfg: FusionConfig,
        reduce_sum: Callable[[Tensor], Tensor] | None = None,
        world_size: int = 1,
    ) -> None:
        super().__init__()
        if world_size < 1:
            raise ValueError(f"`world_size` must be >= 1, got {world_size}")
        if world_size > 1 and reduce_sum is None:
            raise ValueError(
                f"`world_size`={world_size} needs `reduce_sum` (e.g. lambda t: accelerator.reduce(t, "
                "reduction='sum')) to normalise the box losses over the processes"
            )
        self.cfg = cfg
        self.tasks = cfg.active_tasks
        self.reduce_sum = reduce_sum
        self.world_size = int(world_size)
        self.matcher = HungarianMatcher(cfg.cost_class, cfg.cost_bbox, cfg.cost_giou)
        weight = torch.ones(cfg.num_classes + 1)
        weight[-1] = cfg.no_object_weight
        self.register_buffer("class_weight", weight)
        self.weighting = UncertaintyWeighting(self.tasks, cfg.init_log_var, cfg.task_weights)

    # ------------------------------------------------------------------------------------------ OSCC, PNR
    def loss_oscc(self, out: dict[str, Tensor], batch: dict) -> Tensor | None:
        mask = _masked(batch, "oscc_mask", out["oscc_logits"].device)
        if not mask.any():
            return None
        labels = batch["oscc_label"].to(mask.device).reshape(-1).long()
        return F.cross_entropy(out["oscc_logits"][mask], labels[mask])

    def loss_pnr(self, out: dict[str, Tensor], batch: dict) -> Tensor | None:
        logits = out["pnr_logits"]
        mask = _masked(batch, "pnr_mask", logits.device)
        if not mask.any():
            return None
        target = batch["pnr_target"].to(logits.device).float()[mask]  # (n, T), rows sum to 1
        log_p = F.log_softmax(logits[mask].float(), dim=-1)
        return F.kl_div(log_p, target, reduction="none").sum(-1).mean()  # KL(target || p) per clip, averaged

    # ------------------------------------------------------------------------------------------ SCOD
    def targets(self, batch: dict, device: torch.device, mask: Tensor) -> list[dict[str, Tensor]]:
        """`labels` (n_b,) and `boxes` (n_b, 4) of each SCOD sample (`mask`) of the batch."""
        boxes, labels, valid = (
            batch["boxes"].to(device),
            batch["box_labels"].to(device),
            batch["box_mask"].to(device).bool(),
        )
        return [
            {"boxes": boxes[i][valid[i]], "labels": labels[i][valid[i]].long()}
            for i in torch.nonzero(mask)[:, 0]
        ]

    def num_boxes(self, batch: dict, device: torch.device) -> Tensor:
        """The L1 / GIoU normaliser: target boxes of the batch's SCOD samples, summed over the processes and
        divided by `world_size` (DETR), at least 1. A collective when `reduce_sum` is set."""
        scod = _masked(batch, "scod_mask", device)
        count = (batch["box_mask"].to(device).bool() & scod[:, None]).sum().float()
        if self.reduce_sum is not None:
            count = self.reduce_sum(count)
        return torch.clamp(count.detach() / self.world_size, min=1.0)

    def loss_labels(self, logits: Tensor, targets: list[dict[str, Tensor]], matches: Matches) -> Tensor:
        """CE over all (n, Q) tokens: matched ones -> their target's class, the others -> no-object."""
        n, q = logits.shape[:2]
        target_classes = torch.full((n, q), self.cfg.num_classes, dtype=torch.long, device=logits.device)
        target_classes[matched_index(matches, logits.device)] = matched_targets(targets, matches, "labels")
        return F.cross_entropy(logits.float().transpose(1, 2), target_classes, weight=self.class_weight)

    def loss_boxes(
        self, boxes: Tensor, targets: list[dict[str, Tensor]], matches: Matches, num_boxes: Tensor
    ) -> tuple[Tensor, Tensor]:
        """(L1, 1 - GIoU) of the matched pairs, each summed and divided by `num_boxes` (0 without a pair)."""
        pred = boxes[matched_index(matches, boxes.device)].float()
        tgt = matched_targets(targets, matches, "boxes").float()
        loss_l1 = F.l1_loss(pred, tgt, reduction="sum") / num_boxes
        giou = torch.diag(
            generalized_box_iou(box_convert(pred, "cxcywh", "xyxy"), box_convert(tgt, "cxcywh", "xyxy"))
        )
        return loss_l1, (1 - giou).sum() / num_boxes

    def loss_scod(self, out: dict, batch: dict, num_boxes: Tensor | None = None) -> dict[str, Tensor] | None:
        """Unweighted `scod_ce`, `scod_l1`, `scod_giou` (and `scod_ce_<i>`, ... for each entry of
        `out["aux_outputs"]`), or None when no sample of the batch is labelled for SCOD.

        `num_boxes` defaults to `self.num_boxes(batch, ...)`; `forward` passes the one it computed on every
        process before this may return None."""
        logits = out["scod_logits"]
        mask = _masked(batch, "scod_mask", logits.device)
        if num_boxes is None:
            num_boxes = self.num_boxes(batch, logits.device)
        if not mask.any():
            return None
        targets = self.targets(batch, logits.device, mask)
        layers = [("", out)] + [(f"_{i}", aux) for i, aux in enumerate(out.get("aux_outputs", ()))]
        parts = {}
        for suffix, layer_out in layers:
            logits = layer_out["scod_logits"][mask]  # (n, Q, C + 1)
            boxes = layer_out["scod_boxes"][mask]  # (n, Q, 4)
            matches = self.matcher(logits, boxes, targets)
            parts[f"scod_ce{suffix}"] = self.loss_labels(logits, targets, matches)
            parts[f"scod_l1{suffix}"], parts[f"scod_giou{suffix}"] = self.loss_boxes(
                boxes, targets, matches, num_boxes
            )
        return parts

    def scod_total(self, parts: dict[str, Tensor]) -> Tensor:
        """The SCOD task loss: `loss_ce * ce + loss_bbox * l1 + loss_giou * giou`, summed over the layers."""
        weights = {
            "scod_ce": self.cfg.loss_ce,
            "scod_l1": self.cfg.loss_bbox,
            "scod_giou": self.cfg.loss_giou,
        }
        suffixes = [k[len("scod_ce") :] for k in parts if k.startswith("scod_ce")]
        return torch.stack([w * parts[name + s] for s in suffixes for name, w in weights.items()]).sum()

    # ------------------------------------------------------------------------------------------ total
    def forward(self, out: dict, batch: dict) -> tuple[Tensor, dict[str, Tensor]]:
        """(uncertainty-weighted total, named terms) for the active tasks labelled in `batch` (see the module
        docstring). With `reduce_sum`, every process must call this every step: it runs one collective, for
        `num_boxes`."""
        # The collective comes first, before any task can drop out, so that no process waits on another.
        num_boxes = self.num_boxes(batch, out["scod_logits"].device) if "scod" in self.tasks else None
        terms: dict[str, Tensor] = {}
        if "oscc" in self.tasks and (loss := self.loss_oscc(out, batch)) is not None:
            terms["oscc"] = loss
        if "pnr" in self.tasks and (loss := self.loss_pnr(out, batch)) is not None:
            terms["pnr"] = loss
        if "scod" in self.tasks and (parts := self.loss_scod(out, batch, num_boxes)) is not None:
            terms["scod"] = self.scod_total(parts)
            terms |= parts
        task_losses = {t: terms[t] for t in self.tasks if t in terms}
        if not task_losses:
            ids = batch.get("clip_id")
            raise ValueError(
                f"no sample of this batch is labelled for any of the tasks {list(self.tasks)} (clips {ids}); "
                "check the masks the dataset sets"
            )
        weighted = self.weighting.contributions(task_losses)
        terms |= {f"weighted_{t}": v for t, v in weighted.items()}
        return torch.stack(list(weighted.values())).sum(), terms
