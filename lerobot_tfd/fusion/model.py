"""`TFDModel` = TFDEncoder + adapters (h_t, h_s) + TaskFusionDecoder. After training only `model.encoder`, a
plain `TFDEncoder`, moves on (`model.encoder.save_pretrained(...)`); the rest is discarded (paper Sec. 3)."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_tfd.data.contract import default_keyframe
from lerobot_tfd.encoders import TFDEncoder
from lerobot_tfd.fusion.adapters import SpatialAdapter, TemporalAdapter
from lerobot_tfd.fusion.config import FusionConfig
from lerobot_tfd.fusion.decoder import TaskFusionDecoder


class TFDModel(nn.Module):
    """The fusion model (see the module docstring).

    Args:
        encoder: the encoder to fine-tune (any backbone family).
        config: decoder / adapter settings; `config.num_frames` is the T every clip must have.
    """

    def __init__(self, encoder: TFDEncoder, config: FusionConfig) -> None:
        super().__init__()
        self.encoder = encoder
        self.config = config
        d = config.d_model
        if encoder.is_video and config.num_frames > encoder.num_frames:
            raise ValueError(
                f"`num_frames`={config.num_frames} exceeds what the TimeSformer takes "
                f"({encoder.num_frames}); build the encoder with num_frames >= {config.num_frames}"
            )
        self.temporal = (
            TemporalAdapter(
                encoder.embed_dim, d, config.num_frames, video=encoder.is_video, mode=config.video_h_t
            )
            if config.uses_time
            else None
        )
        self.spatial = (
            SpatialAdapter(
                encoder.embed_dim,
                d,
                encoder.num_patches,
                encoder_layers=config.resnet_adapter_layers if encoder.dense_is_conv_map else 0,
                num_heads=config.num_heads,
                dim_feedforward=config.dim_feedforward,
                dropout=config.dropout,
            )
            if config.uses_space
            else None
        )
        self.decoder = TaskFusionDecoder(config)

    def forward(self, frames: Tensor, keyframe: Tensor | None = None) -> dict[str, Tensor]:
        """frames (B, T, 3, H, W) uint8 or float [0, 1]; keyframe (B,) indices (default: the middle frame).

        Returns `oscc_logits` (B, 2), `pnr_logits` (B, T), `scod_logits` (B, 8, C + 1), `scod_boxes` (B, 8, 4)
        for the active tasks.
        """
        if frames.ndim != 5:
            raise ValueError(f"`frames` must be (B, T, 3, H, W), got shape {tuple(frames.shape)}")
        b, t = frames.shape[:2]
        if t != self.config.num_frames:
            raise ValueError(
                f"clips have T={t} frames but the model was built for T={self.config.num_frames}"
            )
        feats = self.encoder.encode_clips(frames)
        h_t = pos_t = h_s = pos_s = None
        if self.temporal is not None:
            h_t, pos_t = self.temporal(feats)
        if self.spatial is not None:
            if keyframe is None:
                keyframe = torch.full((b,), default_keyframe(t), dtype=torch.long, device=frames.device)
            keyframe = keyframe.reshape(-1)
            if keyframe.shape[0] != b or int(keyframe.min()) < 0 or int(keyframe.max()) >= t:
                raise ValueError(f"`keyframe` must hold {b} indices in [0, {t}), got {keyframe.tolist()}")
            h_s, pos_s = self.spatial(feats, keyframe)
        return self.decoder(h_t, pos_t, h_s, pos_s)

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """Trainable parameters split into `encoder` and `decoder` (adapters and heads included)."""
        enc = [p for p in self.encoder.parameters() if p.requires_grad]
        ids = {id(p) for p in self.encoder.parameters()}
        dec = [p for p in self.parameters() if p.requires_grad and id(p) not in ids]
        return {"encoder": enc, "decoder": dec}
