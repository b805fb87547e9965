"""The Task Fusion Decoder (Huo et al. 2023, Eq. 1-3): task tokens talk to each other, then to the encoder.

Layer k, for the active task tokens z (z1 OSCC, z2 PNR, z3..z10 SCOD when `tasks="all"`):

    f^k         = SelfAttention(z^k)                              over all tokens
    z^{k+1}_t   = CrossAttention(queries f^k_{1,2},  memory h_t)  temporal tokens -> per-frame features
    z^{k+1}_s   = CrossAttention(queries f^k_{3..10}, memory h_s) SCOD tokens -> keyframe patches
    z^{k+1}     = FFN(z^{k+1})

followed, after the last layer, by one MLP per token: OSCC 2 logits, PNR T logits, and per SCOD token class
logits (C classes + no-object) and a sigmoid box (cx, cy, w, h).

As DETR's decoder (and the STYLE notes): batch-first, the decoder input starts at zero and each token's
identity rides on a learned query embedding added to queries and keys at every layer (never to values);
memory position embeddings are added to keys only. Post-norm by default (DETR, the authors' prototype);
`norm_first=True` gives pre-norm. The paper's "10 MLP layers for 10 different task tokens" are kept: each SCOD
token has its own class and box heads (`TokenwiseLinear`), not DETR's shared ones.

With `aux_loss=True` (DETR's auxiliary decoding losses) and while training, the output also holds
`aux_outputs`: one dict of `scod_logits` / `scod_boxes` per earlier layer (layers 0 .. num_layers - 2, in
order), the same SCOD heads (after the same final norm) applied to that layer's tokens. Evaluation outputs
never carry it, so metrics and gathering code see the same keys with the flag on or off.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_tfd.fusion.config import FusionConfig


class TokenwiseLinear(nn.Module):
    """A separate Linear(in, out) for each of n tokens, applied in one einsum: (B, n, in) -> (B, n, out)."""

    def __init__(self, n: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.empty(n, in_features, out_features))
        self.bias = nn.Parameter(torch.zeros(n, out_features))
        bound = in_features**-0.5
        nn.init.uniform_(self.weight, -bound, bound)  # nn.Linear's default range
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: Tensor) -> Tensor:
        return torch.einsum("bni,nio->bno", x, self.weight) + self.bias


class TokenwiseMLP(nn.Module):
    """`layers` TokenwiseLinear with ReLU between them (DETR's MLP, one per token)."""

    def __init__(self, n: int, in_features: int, hidden: int, out_features: int, layers: int) -> None:
        super().__init__()
        dims = [in_features] + [hidden] * (layers - 1) + [out_features]
        self.layers = nn.ModuleList(
            TokenwiseLinear(n, a, b) for a, b in zip(dims[:-1], dims[1:], strict=True)
        )

    def forward(self, x: Tensor) -> Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = torch.relu(x)
        return x


class Attention(nn.Module):
    """Multi-head attention, batch-first, on `scaled_dot_product_attention` (lean: the decoder's matrices are
    small, so per-call overhead, not arithmetic, is what costs on a CPU)."""

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.num_heads, self.dropout = num_heads, dropout
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, query: Tensor, key: Tensor, value: Tensor) -> Tensor:
        """query (B, Nq, d), key / value (B, Nk, d) -> (B, Nq, d)."""
        b, nq, d = query.shape
        h = self.num_heads
        q = self.q(query).view(b, nq, h, d // h).transpose(1, 2)  # (B, h, Nq, d/h)
        k = self.k(key).view(b, key.shape[1], h, d // h).transpose(1, 2)
        v = self.v(value).view(b, value.shape[1], h, d // h).transpose(1, 2)
        out = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return self.proj(out.transpose(1, 2).reshape(b, nq, d))


class EncoderLayer(nn.Module):
    """A post-norm transformer encoder layer (positions added to queries and keys), for ResNet maps."""

    def __init__(self, dim: int, num_heads: int, dim_feedforward: int, dropout: float) -> None:
        super().__init__()
        self.attn = Attention(dim, num_heads, dropout)
        self.ffn = nn.Sequential(
            nn.Linear(dim, dim_feedforward), nn.ReLU(), nn.Dropout(dropout), nn.Linear(dim_feedforward, dim)
        )
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.drop1, self.drop2 = nn.Dropout(dropout), nn.Dropout(dropout)

    def forward(self, x: Tensor, pos: Tensor) -> Tensor:
        qk = x + pos
        x = self.norm1(x + self.drop1(self.attn(qk, qk, x)))
        return self.norm2(x + self.drop2(self.ffn(x)))


class FusionLayer(nn.Module):
    """One decoder layer: self-attention over all tokens, grouped cross-attention, feed-forward."""

    def __init__(self, cfg: FusionConfig, n_time: int, n_space: int) -> None:
        super().__init__()
        d, h, p = cfg.d_model, cfg.num_heads, cfg.dropout
        self.n_time, self.n_space = n_time, n_space
        self.norm_first = cfg.norm_first
        self.self_attn = Attention(d, h, p)
        self.cross_time = Attention(d, h, p) if n_time else None
        self.cross_space = Attention(d, h, p) if n_space else None
        self.ffn = nn.Sequential(
            nn.Linear(d, cfg.dim_feedforward), nn.ReLU(), nn.Dropout(p), nn.Linear(cfg.dim_feedforward, d)
        )
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop1, self.drop2, self.drop3 = nn.Dropout(p), nn.Dropout(p), nn.Dropout(p)

    def _self(self, z: Tensor, query_pos: Tensor) -> Tensor:
        qk = z + query_pos
        return self.self_attn(qk, qk, z)

    def _cross(self, z: Tensor, query_pos: Tensor, memory: dict[str, tuple[Tensor, Tensor]]) -> Tensor:
        parts = []
        if self.n_time:
            zt, mem, pos = z[:, : self.n_time], *memory["time"]
            parts.append(self.cross_time(zt + query_pos[:, : self.n_time], mem + pos, mem))
        if self.n_space:
            zs, mem, pos = z[:, self.n_time :], *memory["space"]
            parts.append(self.cross_space(zs + query_pos[:, self.n_time :], mem + pos, mem))
        return torch.cat(parts, dim=1)

    def forward(self, z: Tensor, query_pos: Tensor, memory: dict[str, tuple[Tensor, Tensor]]) -> Tensor:
        """z, query_pos: (B, n_tokens, d); memory: {"time": (h_t, pos_t), "space": (h_s, pos_s)}."""
        if self.norm_first:
            z = z + self.drop1(self._self(self.norm1(z), query_pos))
            z = z + self.drop2(self._cross(self.norm2(z), query_pos, memory))
            return z + self.drop3(self.ffn(self.norm3(z)))
        z = self.norm1(z + self.drop1(self._self(z, query_pos)))
        z = self.norm2(z + self.drop2(self._cross(z, query_pos, memory)))
        return self.norm3(z + self.drop3(self.ffn(z)))


class TaskFusionDecoder(nn.Module):
    """Task tokens + `num_layers` FusionLayers + one head per token (see the module docstring)."""

    def __init__(self, cfg: FusionConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.n_time = 2 if cfg.uses_time else 0  # z1 OSCC, z2 PNR
        self.n_space = cfg.num_scod_tokens if cfg.uses_space else 0  # z3..z10 SCOD
        # task-token identity
        self.query_embed = nn.Parameter(torch.randn(self.n_time + self.n_space, d) * 0.02)
        self.layers = nn.ModuleList(
            FusionLayer(cfg, self.n_time, self.n_space) for _ in range(cfg.num_layers)
        )
        self.final_norm = nn.LayerNorm(d) if cfg.norm_first else nn.Identity()
        if self.n_time:
            self.oscc_head = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, 2))
            self.pnr_head = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, cfg.num_frames))
        if self.n_space:
            self.scod_class_head = TokenwiseLinear(self.n_space, d, cfg.num_classes + 1)
            self.scod_box_head = TokenwiseMLP(self.n_space, d, d, 4, layers=3)

    @property
    def num_tokens(self) -> int:
        return self.n_time + self.n_space

    def scod_heads(self, z: Tensor) -> dict[str, Tensor]:
        """Tokens z (B, n_tokens, d) -> `scod_logits` (B, 8, C + 1), `scod_boxes` (B, 8, 4) (cxcywh, 0..1)."""
        zs = z[:, self.n_time :]
        return {"scod_logits": self.scod_class_head(zs), "scod_boxes": self.scod_box_head(zs).sigmoid()}

    def forward(
        self,
        h_t: Tensor | None = None,
        pos_t: Tensor | None = None,
        h_s: Tensor | None = None,
        pos_s: Tensor | None = None,
    ) -> dict[str, Any]:
        """h_t (B, N_t, d) with pos_t broadcastable to it; h_s (B, N_s, d) with pos_s -> head outputs (and,
        with `aux_loss` while training, `aux_outputs`: a list of num_layers - 1 dicts of SCOD outputs)."""
        ref = h_t if h_t is not None else h_s
        if ref is None:
            raise ValueError("the decoder needs `h_t` (temporal tasks) or `h_s` (SCOD)")
        b = ref.shape[0]
        memory = {}
        if self.n_time:
            if h_t is None:
                raise ValueError("tasks include OSCC/PNR but no `h_t` was given")
            memory["time"] = (h_t, pos_t if pos_t is not None else torch.zeros_like(h_t))
        if self.n_space:
            if h_s is None:
                raise ValueError("tasks include SCOD but no `h_s` was given")
            memory["space"] = (h_s, pos_s if pos_s is not None else torch.zeros_like(h_s))
        query_pos = self.query_embed.unsqueeze(0).expand(b, -1, -1)  # (B, n, d)
        z = torch.zeros_like(query_pos)  # DETR: the decoder input starts at zero
        aux = bool(self.cfg.aux_loss and self.n_space and self.training)
        intermediate = []
        for i, layer in enumerate(self.layers):
            z = layer(z, query_pos, memory)
            if aux and i < len(self.layers) - 1:
                intermediate.append(self.final_norm(z))
        z = self.final_norm(z)
        out: dict = {}
        if self.n_time:
            out["oscc_logits"] = self.oscc_head(z[:, 0])  # (B, 2)
            out["pnr_logits"] = self.pnr_head(z[:, 1])  # (B, T)
        if self.n_space:
            out |= self.scod_heads(z)  # (B, 8, C + 1), (B, 8, 4)
        if aux:
            out["aux_outputs"] = [self.scod_heads(zi) for zi in intermediate]
        return out
