"""The TFD losses (paper Sec. 3.2) and their uncertainty weighting (Eq. 5).

* OSCC: cross-entropy over 2 classes.
* PNR: KL(D_pnr || softmax(logits)) over the T frames, with D_pnr one-hot at the PNR frame and uniform 1/T for
  clips without a state change (the paper; Ego4D / EgoVLP instead mask PNR to positives).
* SCOD: DETR's set loss -- Hungarian matching, then CE over all tokens (unmatched -> no-object, weighted
  `no_object_weight`), L1 and GIoU on matched pairs, divided by the number of boxes (at least 1).
* Total: sum_i 0.5 * exp(-s_i) * L_i + 0.5 * s_i with learned s_i = log sigma_i^2 (Kendall et al. 2018;
  equal to Eq. 5's 1/(2 sigma^2) L + log sigma).

Every term is averaged over the samples labelled for it (`oscc_mask`, `pnr_mask`, `scod_mask`), so a batch may
mix OSCC/PNR clips and SCOD frames. A task with no labelled sample in the batch drops out of that step's sum;
a batch with none at all is an error. Terms come back unweighted and weighted, as DETR logs them.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchvision.ops import box_convert, generalized_box_iou

from lerobot_tfd.data.contract import check_boxes
from lerobot_tfd.fusion.config import FusionConfig
from lerobot_tfd.fusion.matcher import HungarianMatcher


class UncertaintyWeighting(nn.Module):
    """Learned log-variances s_i, one per task: total = sum_i 0.5 exp(-s_i) L_i + 0.5 s_i."""

    def __init__(self, tasks: tuple[str, ...], init: float = 0.0) -> None:
        super().__init__()
        self.log_vars = nn.ParameterDict({t: nn.Parameter(torch.tensor(float(init))) for t in tasks})

    def forward(self, losses: dict[str, Tensor]) -> Tensor:
        terms = [
            0.5 * torch.exp(-self.log_vars[t]) * loss + 0.5 * self.log_vars[t] for t, loss in losses.items()
        ]
        return torch.stack(terms).sum()

    def sigmas(self) -> dict[str, float]:
        """sigma_i = exp(s_i / 2), for logs and model cards (reviewer 2 asked for them)."""
        return {t: float(torch.exp(0.5 * s.detach())) for t, s in self.log_vars.items()}


def _masked(batch: dict, key: str, device: torch.device) -> Tensor:
    return batch[key].to(device).bool().reshape(-1)


class TFDCriterion(nn.Module):
    """OSCC, PNR and SCOD losses of the active tasks, and their uncertainty-weighted sum."""

    def __init__(self, cfg: FusionConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.tasks = cfg.active_tasks
        self.matcher = HungarianMatcher(cfg.cost_class, cfg.cost_bbox, cfg.cost_giou)
        weight = torch.ones(cfg.num_classes + 1)
        weight[-1] = cfg.no_object_weight
        self.register_buffer("class_weight", weight)
        self.weighting = UncertaintyWeighting(self.tasks, cfg.init_log_var)

    # ------------------------------------------------------------------------------------------ terms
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

    def targets(self, batch: dict, device: torch.device, mask: Tensor) -> list[dict[str, Tensor]]:
        boxes, labels, valid = (
            batch["boxes"].to(device),
            batch["box_labels"].to(device),
            batch["box_mask"].to(device),
        )
        return [
            {"boxes": boxes[i][valid[i]], "labels": labels[i][valid[i]].long()}
            for i in torch.nonzero(mask)[:, 0]
        ]

    def loss_scod(self, out: dict[str, Tensor], batch: dict) -> dict[str, Tensor] | None:
        logits, boxes = out["scod_logits"], out["scod_boxes"]
        mask = _masked(batch, "scod_mask", logits.device)
        if not mask.any():
            return None
        ids = batch.get("clip_id")
        check_boxes(
            batch["boxes"][mask.cpu()],
            batch["box_mask"][mask.cpu()],
            [ids[i] for i in torch.nonzero(mask.cpu())[:, 0]] if ids is not None else "?",
        )
        logits, boxes = logits[mask], boxes[mask]  # (n, Q, C+1), (n, Q, 4)
        targets = self.targets(batch, logits.device, mask)
        matches = self.matcher(logits, boxes, targets)
        n, q = logits.shape[:2]
        no_object = self.cfg.num_classes
        target_classes = torch.full((n, q), no_object, dtype=torch.long, device=logits.device)
        src_b = torch.cat([torch.full_like(src, i) for i, (src, _) in enumerate(matches)]).to(logits.device)
        src_q = torch.cat([src for src, _ in matches]).to(logits.device)
        if src_q.numel():
            target_classes[src_b, src_q] = torch.cat(
                [t["labels"][j] for t, (_, j) in zip(targets, matches, strict=True)]
            )
        loss_ce = F.cross_entropy(logits.float().transpose(1, 2), target_classes, weight=self.class_weight)
        num_boxes = max(1, sum(len(t["labels"]) for t in targets))
        if src_q.numel():
            pred = boxes[src_b, src_q].float()
            tgt = torch.cat([t["boxes"][j] for t, (_, j) in zip(targets, matches, strict=True)]).float()
            loss_l1 = F.l1_loss(pred, tgt, reduction="sum") / num_boxes
            giou = torch.diag(
                generalized_box_iou(box_convert(pred, "cxcywh", "xyxy"), box_convert(tgt, "cxcywh", "xyxy"))
            )
            loss_giou = (1 - giou).sum() / num_boxes
        else:  # annotated frames without any box: only the no-object classification counts
            loss_l1 = loss_giou = boxes.sum() * 0.0
        total = self.cfg.loss_ce * loss_ce + self.cfg.loss_bbox * loss_l1 + self.cfg.loss_giou * loss_giou
        return {"scod": total, "scod_ce": loss_ce, "scod_l1": loss_l1, "scod_giou": loss_giou}

    # ------------------------------------------------------------------------------------------ total
    def forward(self, out: dict[str, Tensor], batch: dict) -> tuple[Tensor, dict[str, Tensor]]:
        """(uncertainty-weighted total, named terms) for the active tasks labelled in `batch`."""
        terms: dict[str, Tensor] = {}
        if "oscc" in self.tasks and (loss := self.loss_oscc(out, batch)) is not None:
            terms["oscc"] = loss
        if "pnr" in self.tasks and (loss := self.loss_pnr(out, batch)) is not None:
            terms["pnr"] = loss
        if "scod" in self.tasks and (parts := self.loss_scod(out, batch)) is not None:
            terms |= parts
        weighted = {t: terms[t] for t in self.tasks if t in terms}
        if not weighted:
            ids = batch.get("clip_id")
            raise ValueError(
                f"no sample of this batch is labelled for any of the tasks {list(self.tasks)} (clips {ids}); "
                "check the masks the dataset sets"
            )
        return self.weighting(weighted), terms
