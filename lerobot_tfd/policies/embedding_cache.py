"""`EmbeddingCache`: a frozen encoder's outputs by dataset frame, so that a training step on a frame seen
before is an MLP step (the policies over a frozen TFDEncoder share it)."""

from __future__ import annotations

import logging

import torch
from torch import Tensor

logger = logging.getLogger(__name__)


class EmbeddingCache:
    """Outputs of a frozen encoder by (camera, dataset frame `index`), with a pixel fingerprint per entry.

    With a frozen encoder and unchanged pixels an embedding never changes, so a training step on a cached
    frame is an MLP step. Each entry keeps a fingerprint of the pixels it was computed from (a fixed random
    projection of a strided sample of them); a revisit whose pixels differ -- image augmentation, or a
    different dataset behind the same indices -- invalidates the cache and switches it off for good.
    """

    SAMPLES = 4096

    def __init__(self) -> None:
        self.enabled = True
        self.hits = 0
        self.misses = 0
        self.invalidations = 0
        self._emb: dict[str, Tensor] = {}
        self._fp: dict[str, Tensor] = {}
        self._valid: dict[str, Tensor] = {}
        self._weights: dict[tuple[int, str], Tensor] = {}

    def __len__(self) -> int:
        return int(sum(v.sum() for v in self._valid.values()))

    def clear(self) -> None:
        self._emb.clear()
        self._fp.clear()
        self._valid.clear()

    def fingerprint(self, images: Tensor) -> Tensor:
        """(B, ...) pixels -> (B,) float64 fingerprint."""
        flat = images.detach().flatten(1)
        stride = max(1, flat.shape[1] // self.SAMPLES)
        sample = flat[:, ::stride].double()
        key = (sample.shape[1], str(sample.device))
        if key not in self._weights:
            gen = torch.Generator().manual_seed(sample.shape[1])
            self._weights[key] = torch.rand(sample.shape[1], generator=gen, dtype=torch.float64).to(
                sample.device
            )
        return sample @ self._weights[key]

    def lookup(self, camera: str, index: Tensor, fp: Tensor) -> tuple[Tensor, Tensor | None]:
        """(hit mask (B,), embeddings of the hits (n_hits, D) or None). A changed fingerprint invalidates."""
        valid = self._valid.get(camera)
        if valid is None:
            self.misses += index.numel()
            return torch.zeros_like(index, dtype=torch.bool), None
        inside = index < valid.shape[0]
        safe = torch.where(inside, index, torch.zeros_like(index))
        known = inside & valid[safe]
        if known.any():
            stale = known & ~torch.isclose(self._fp[camera][safe], fp, rtol=1e-6, atol=1e-6)
            if stale.any():
                self.invalidations += int(stale.sum())
                self.enabled = False
                self.clear()
                logger.warning(
                    "embedding cache: the pixels of frame index %d (camera %s) changed since it was cached "
                    "(image augmentation?); the cache is cleared and switched off for this run",
                    int(index[stale][0]),
                    camera,
                )
                self.misses += index.numel()
                return torch.zeros_like(index, dtype=torch.bool), None
        self.hits += int(known.sum())
        self.misses += int((~known).sum())
        return known, self._emb[camera][safe[known]]

    def store(self, camera: str, index: Tensor, fp: Tensor, emb: Tensor) -> None:
        if not self.enabled or index.numel() == 0:
            return
        needed = int(index.max()) + 1
        if camera not in self._valid:
            self._emb[camera] = emb.new_zeros(0, emb.shape[1])
            self._fp[camera] = fp.new_zeros(0)
            self._valid[camera] = torch.zeros(0, dtype=torch.bool, device=emb.device)
        if needed > self._valid[camera].shape[0]:
            size = max(needed, 2 * self._valid[camera].shape[0], 1024)
            grow = size - self._valid[camera].shape[0]
            self._emb[camera] = torch.cat([self._emb[camera], emb.new_zeros(grow, emb.shape[1])])
            self._fp[camera] = torch.cat([self._fp[camera], fp.new_zeros(grow)])
            self._valid[camera] = torch.cat([self._valid[camera], self._valid[camera].new_zeros(grow)])
        self._emb[camera][index] = emb.detach()
        self._fp[camera][index] = fp
        self._valid[camera][index] = True
