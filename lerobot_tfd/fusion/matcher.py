"""Hungarian matching of SCOD token predictions to ground-truth boxes (DETR, Carion et al. 2020).

Cost of assigning prediction i to target j: `cost_class * -p_i(class_j) + cost_bbox * L1(b_i, b_j)
+ cost_giou * -GIoU(b_i, b_j)`, solved per sample with `scipy.optimize.linear_sum_assignment`. Each sample
gets min(num_queries, num_targets) pairs.
"""

from __future__ import annotations

import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor, nn
from torchvision.ops import box_convert, generalized_box_iou


class HungarianMatcher(nn.Module):
    """Args: cost_class, cost_bbox, cost_giou -- weights of the three costs (not all zero)."""

    def __init__(self, cost_class: float = 1.0, cost_bbox: float = 5.0, cost_giou: float = 2.0) -> None:
        super().__init__()
        if cost_class == cost_bbox == cost_giou == 0:
            raise ValueError("all matching costs are 0")
        self.cost_class, self.cost_bbox, self.cost_giou = cost_class, cost_bbox, cost_giou

    @torch.no_grad()
    def forward(
        self, logits: Tensor, boxes: Tensor, targets: list[dict[str, Tensor]]
    ) -> list[tuple[Tensor, Tensor]]:
        """
        Args:
            logits: (B, Q, C + 1) class logits of the SCOD tokens.
            boxes: (B, Q, 4) predicted boxes, normalised cxcywh.
            targets: B dicts with `labels` (n_b,) int64 and `boxes` (n_b, 4) normalised cxcywh.
        Returns:
            B pairs (query indices, target indices), int64, each of length min(Q, n_b).
        """
        b, q = logits.shape[:2]
        sizes = [len(t["labels"]) for t in targets]
        if len(targets) != b:
            raise ValueError(f"{len(targets)} target sets for a batch of {b}")
        if sum(sizes) == 0:
            empty = torch.zeros(0, dtype=torch.int64)
            return [(empty, empty) for _ in range(b)]
        prob = logits.flatten(0, 1).float().softmax(-1)  # (B*Q, C+1)
        out_boxes = boxes.flatten(0, 1).float()  # (B*Q, 4)
        tgt_labels = torch.cat([t["labels"] for t in targets]).to(logits.device)
        tgt_boxes = torch.cat([t["boxes"] for t in targets]).to(boxes.device).float()
        cost = (
            self.cost_class * -prob[:, tgt_labels]
            + self.cost_bbox * torch.cdist(out_boxes, tgt_boxes, p=1)
            + self.cost_giou
            * -generalized_box_iou(
                box_convert(out_boxes, "cxcywh", "xyxy"), box_convert(tgt_boxes, "cxcywh", "xyxy")
            )
        )  # (B*Q, sum n_b)
        cost = cost.view(b, q, -1).cpu()
        matches = []
        for i, c in enumerate(cost.split(sizes, dim=-1)):
            rows, cols = linear_sum_assignment(c[i].numpy())
            matches.append(
                (torch.as_tensor(rows, dtype=torch.int64), torch.as_tensor(cols, dtype=torch.int64))
            )
        return matches
