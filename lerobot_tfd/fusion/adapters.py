"""From encoder features to the decoder's two memories (paper Sec. 3.1 and appendix A):

* `h_t` (temporal tasks): per-frame global features projected to d_model, with a learned temporal position
  embedding (T entries); for the TimeSformer the clip CLS token (the appendix), optionally followed by the
  per-frame tokens of the joint pass.
* `h_s` (SCOD): the keyframe's dense tokens projected to d_model, with a learned spatial position embedding
  (one per patch / layer4 cell). For a ResNet, two transformer encoder layers first turn the convolutional
  map into patch-like features (the appendix's "additional transformer encoder").

Position embeddings are returned separately; the decoder adds them to keys (DETR), not to values.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_tfd.encoders.base import ClipFeatures
from lerobot_tfd.fusion.decoder import EncoderLayer


class TemporalAdapter(nn.Module):
    """ClipFeatures -> (h_t (B, N_t, d), pos_t (1, N_t, d))."""

    def __init__(
        self, embed_dim: int, d_model: int, num_frames: int, video: bool = False, mode: str = "cls"
    ) -> None:
        super().__init__()
        self.video, self.mode = video, mode
        self.proj = nn.Linear(embed_dim, d_model)
        n = 1 if video and mode == "cls" else (1 + num_frames if video else num_frames)
        self.pos = nn.Parameter(torch.randn(1, n, d_model) * 0.02)  # learned temporal position embedding

    def forward(self, feats: ClipFeatures) -> tuple[Tensor, Tensor]:
        if not self.video:
            tokens = feats.frame_global  # (B, T, D)
        elif self.mode == "cls":
            tokens = feats.clip_global[:, None]  # (B, 1, D)
        else:
            tokens = torch.cat([feats.clip_global[:, None], feats.frame_global], dim=1)  # (B, 1 + T, D)
        if tokens.shape[1] != self.pos.shape[1]:
            raise ValueError(f"h_t has {tokens.shape[1]} tokens, the temporal embedding {self.pos.shape[1]}")
        return self.proj(tokens), self.pos


class SpatialAdapter(nn.Module):
    """ClipFeatures + keyframe index (B,) -> (h_s (B, P, d), pos_s (1, P, d))."""

    def __init__(
        self,
        embed_dim: int,
        d_model: int,
        num_patches: int,
        encoder_layers: int = 0,
        num_heads: int = 8,
        dim_feedforward: int = 1024,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        self.proj = nn.Linear(embed_dim, d_model)
        # learned spatial position embedding
        self.pos = nn.Parameter(torch.randn(1, num_patches, d_model) * 0.02)
        self.encoder = nn.ModuleList(
            EncoderLayer(d_model, num_heads, dim_feedforward, dropout) for _ in range(encoder_layers)
        )

    def forward(self, feats: ClipFeatures, keyframe: Tensor) -> tuple[Tensor, Tensor]:
        dense = feats.dense  # (B, T, P, D)
        b = dense.shape[0]
        if dense.shape[2] != self.pos.shape[1]:
            raise ValueError(
                f"keyframe has {dense.shape[2]} patches, the spatial embedding {self.pos.shape[1]}"
            )
        key = dense[torch.arange(b, device=dense.device), keyframe.to(dense.device).long()]  # (B, P, D)
        h = self.proj(key)  # (B, P, d)
        for layer in self.encoder:  # ResNet: adapt the conv map to patch-like tokens
            h = layer(h, self.pos)
        return h, self.pos
