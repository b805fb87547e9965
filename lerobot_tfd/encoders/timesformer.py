"""The EgoVLP family: the Frozen-in-Time space-time transformer (divided space-time attention).

Architecture as in Bain et al., "Frozen in Time" (ICCV 2021), used by EgoVLP (Lin et al., NeurIPS 2022;
showlab/EgoVLP `model/video_transformer.py`): a ViT-B/16 whose blocks attend first across time, then across
space, with one CLS token shared by all frames.

* Tokens: `[CLS] + T*P` patch tokens, frame-major (all patches of frame 0, then frame 1, ...). Each patch
  gets the spatial `pos_embed[1 + p]` plus the temporal `temporal_embed[t]`; CLS gets `pos_embed[0]`.
* Attention (both kinds): the CLS query attends to every token; a patch query attends to the CLS token plus
  the tokens of its group -- the same patch position in every frame (time) or every patch of its frame
  (space).
* Block ("frozen-in-time" style): `t = x + TimeAttn(norm3(x))`; `s = x + SpaceAttn(norm1(t))` -- note the
  space residual starts again from `x`; `out = s + MLP(norm2(s))`.
* Output: the final LayerNorm over all tokens.

Parameter names follow EgoVLP's so its `module.video_model.*` weights load once the prefix is stripped.
Time attention starts at zero (EgoVLP's `time_init='zeros'`: qkv 0, proj weight 1), so an untrained model
begins as a per-frame ViT. Attention uses `scaled_dot_product_attention`; EgoVLP's attention dropout is
defined there but never applied, so none is here either.

Checkpoints imported (`checkpoint_layout`): EgoVLP's `egovlp.pth`, `["state_dict"]` with
`module.video_model.*` keys (text model and projections dropped), and the TFD authors' `egovlp84.pth` (flat)
too. `temporal_embed` is sliced or padded to the model's frame count, as EgoVLP's `_inflate_positional_embeds`
does, and `pos_embed` resampled when the model runs at another image size than the checkpoint.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from einops import rearrange, repeat
from timm.layers import Mlp
from torch import Tensor, nn

from lerobot_tfd.encoders.base import (
    Backbone,
    BackboneSpec,
    CamLayer,
    CheckpointLayout,
    ClipFeatures,
    embed_width_hint,
    resample_pos_embed,
    tokens_to_grid,
    trunc_normal_init,
)

_EGOVLP_REF = (
    "showlab/EgoVLP model/video_transformer.py; val transform Resize(256), CenterCrop(256), Resize(224)"
)


class DividedAttention(nn.Module):
    """Multi-head attention within groups of tokens (one frame, or one patch position across frames)."""

    def __init__(self, dim: int, num_heads: int, zero_init: bool = False) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=True)
        self.proj = nn.Linear(dim, dim)
        self.zero_init = zero_init

    def reset_parameters(self) -> None:
        if self.zero_init:
            nn.init.zeros_(self.qkv.weight)
            nn.init.zeros_(self.qkv.bias)
            # A unit projection lets gradients reach qkv while the output starts at zero (EgoVLP's choice).
            nn.init.ones_(self.proj.weight)
            nn.init.zeros_(self.proj.bias)

    def forward(self, x: Tensor, over: str, frames: int, patches: int) -> Tensor:
        """x: (B, 1 + T*P, D); `over` is "space" (groups = frames) or "time" (groups = patch positions)."""
        q, k, v = rearrange(self.qkv(x), "b n (three h d) -> three b h n d", three=3, h=self.num_heads)

        cls_out = F.scaled_dot_product_attention(q[:, :, :1], k, v)  # (B, h, 1, d): CLS sees everything

        group = "b h (t p) d -> (b t) h p d" if over == "space" else "b h (t p) d -> (b p) h t d"
        n_groups = frames if over == "space" else patches
        q_, k_, v_ = (rearrange(z[:, :, 1:], group, t=frames, p=patches) for z in (q, k, v))
        cls_k, cls_v = (repeat(z[:, :, :1], "b h 1 d -> (b g) h 1 d", g=n_groups) for z in (k, v))
        out = F.scaled_dot_product_attention(q_, torch.cat([cls_k, k_], 2), torch.cat([cls_v, v_], 2))
        ungroup = "(b t) h p d -> b h (t p) d" if over == "space" else "(b p) h t d -> b h (t p) d"
        out = rearrange(out, ungroup, t=frames, p=patches)  # (B, h, T*P, d)

        out = torch.cat([cls_out, out], dim=2)  # (B, h, 1 + T*P, d)
        return self.proj(rearrange(out, "b h n d -> b n (h d)"))


class SpaceTimeBlock(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = DividedAttention(dim, num_heads)
        self.timeattn = DividedAttention(dim, num_heads, zero_init=True)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(in_features=dim, hidden_features=int(dim * mlp_ratio), act_layer=nn.GELU)
        self.norm3 = nn.LayerNorm(dim, eps=1e-6)

    def forward(self, x: Tensor, frames: int, patches: int) -> Tensor:
        time_residual = x + self.timeattn(self.norm3(x), "time", frames, patches)
        space_residual = x + self.attn(self.norm1(time_residual), "space", frames, patches)
        return space_residual + self.mlp(self.norm2(space_residual))


class SpaceTimeTransformer(Backbone):
    """Frozen-in-Time TimeSformer (see the module docstring).

    Args:
        embed_dim, depth, num_heads: ViT-B/16 by default (EgoVLP's `base_patch16_224`).
        img_size: square input side; sets the spatial `pos_embed` grid.
        num_frames: the most frames a clip may have (length of `temporal_embed`).
    """

    family = "egovlp"
    variants = (
        BackboneSpec(
            "egovlp-timesformer",
            family,
            {"embed_dim": 768, "depth": 12, "num_heads": 12},
            768,
            resize_size=256,
            crop_size=256,
            is_video=True,
            reference=_EGOVLP_REF,
        ),
    )
    kind = "an EgoVLP TimeSformer"
    card_description = (
        "EgoVLP TimeSformer (Lin et al., *Egocentric Video-Language Pretraining*, NeurIPS 2022; "
        "Frozen-in-Time space-time attention)"
    )
    checkpoint_layout = CheckpointLayout(
        containers=("state_dict",),
        wrappers=("video_model.",),
        # A ViT's keys (as MVP's) plus the temporal embedding: more specific than a plain ViT's.
        markers=("blocks.0.attn.qkv.weight", "temporal_embed"),
    )
    cam_layer_name = "blocks[-1].norm1"  # as a ViT's, each frame encoded as a one-frame clip
    feature_module = "norm"  # the final norm over all tokens
    patch_size = 16
    is_video = True

    def __init__(
        self,
        embed_dim: int = 768,
        depth: int = 12,
        num_heads: int = 12,
        img_size: int = 224,
        num_frames: int = 16,
    ) -> None:
        super().__init__()
        self.check_image_size(img_size, type(self).__name__)
        if num_frames < 1:
            raise ValueError(f"`num_frames` must be >= 1, got {num_frames=}")
        self.embed_dim = embed_dim
        self.img_size = img_size
        self.num_frames = num_frames
        grid = self.grid_size(img_size)
        self.patches_per_frame = grid[0] * grid[1]

        self.patch_embed = nn.Module()
        self.patch_embed.proj = nn.Conv2d(3, embed_dim, kernel_size=self.patch_size, stride=self.patch_size)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, self.patches_per_frame + 1, embed_dim))
        self.temporal_embed = nn.Parameter(torch.zeros(1, num_frames, embed_dim))
        self.blocks = nn.ModuleList([SpaceTimeBlock(embed_dim, num_heads) for _ in range(depth)])
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        self.apply(trunc_normal_init)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.trunc_normal_(self.cls_token, std=0.02)
        nn.init.zeros_(self.temporal_embed)
        for block in self.blocks:
            block.timeattn.reset_parameters()

    @classmethod
    def build(cls, spec: BackboneSpec, image_size: int, num_frames: int) -> SpaceTimeTransformer:
        return cls(**spec.arch, img_size=image_size, num_frames=num_frames)

    def forward_features(self, x: Tensor) -> Tensor:
        """Normalised clips (B, T, 3, H, W) -> all tokens after the final norm (B, 1 + T*P, D)."""
        b, t = x.shape[:2]
        if t > self.num_frames:
            raise ValueError(f"clip has {t} frames but this model was built for at most {self.num_frames}")
        patches = self.patch_embed.proj(x.flatten(0, 1))  # (B*T, D, h, w)
        patches = rearrange(patches, "(b t) d h w -> b t (h w) d", b=b, t=t)  # (B, T, P, D)
        p = patches.shape[2]
        if p != self.patches_per_frame:
            raise ValueError(f"frames give {p} patches but `pos_embed` has {self.patches_per_frame}")
        patches = patches + self.pos_embed[:, None, 1:] + self.temporal_embed[:, :t, None]  # (B, T, P, D)
        cls = (self.cls_token + self.pos_embed[:, :1]).expand(b, -1, -1)  # (B, 1, D)
        tokens = torch.cat([cls, patches.flatten(1, 2)], dim=1)  # (B, 1 + T*P, D)
        for block in self.blocks:
            tokens = block(tokens, t, p)
        return self.norm(tokens)

    def encode_frames(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Each image as a one-frame clip, as the TFD downstream code encodes observations.

        Normalised images (N, 3, H, W) -> CLS (N, D), patch tokens (N, P, D).
        """
        tokens = self.forward_features(x[:, None])  # (N, 1 + P, D)
        return tokens[:, 0], tokens[:, 1:]

    def encode_clips(self, x: Tensor, mode: str = "joint") -> ClipFeatures:
        """Normalised clips (B, T, 3, H, W) -> `ClipFeatures`.

        `mode="joint"` (default): one pass with attention across the T frames. `clip_global` is the shared
        CLS token; `dense` the patch tokens; `frame_global` each frame's mean patch token (a clip has only
        one CLS token).
        `mode="frames"`: every frame encoded alone as a one-frame clip (how the TFD downstream code uses
        EgoVLP); `frame_global` is each frame's CLS and `clip_global` their mean.
        """
        if mode != "joint":
            return super().encode_clips(x, mode)  # "frames", or the base class's error
        b, t = x.shape[:2]
        tokens = self.forward_features(x)  # (B, 1 + T*P, D)
        dense = tokens[:, 1:].unflatten(1, (t, -1))  # (B, T, P, D)
        return ClipFeatures(
            frame_global=dense.mean(dim=2),  # (B, T, D)
            dense=dense,
            clip_global=tokens[:, 0],  # (B, D)
            grid=self.grid_size(x.shape[-1]),
        )

    def cam_layer(self, grid: tuple[int, int]) -> CamLayer:
        """The last block's `norm1`, the CLS token dropped and the patches reshaped to the grid."""
        return self.blocks[-1].norm1, tokens_to_grid(grid, 1), self.cam_layer_name

    @classmethod
    def checkpoint_size_hint(cls, state_dict: Mapping[str, Tensor], spec: BackboneSpec) -> str:
        return embed_width_hint(cls, state_dict, spec, "pos_embed")

    @classmethod
    def adapt_checkpoint(
        cls, state_dict: dict[str, Tensor], target: Mapping[str, Tensor], temporal_fix: str = "zeros"
    ) -> list[str]:
        """`pos_embed` resampled to the grid; `temporal_embed` sliced, or extended by `temporal_fix`."""
        adapted = resample_pos_embed(state_dict, target, "pos_embed", "pos_embed")
        if "temporal_embed" in state_dict and "temporal_embed" in target:
            adapted += _fit_temporal_embed(state_dict, target["temporal_embed"].shape[1], temporal_fix)
        return adapted


def _fit_temporal_embed(state_dict: dict[str, Tensor], want_frames: int, temporal_fix: str) -> list[str]:
    """Slice (more frames) or inflate (fewer: `zeros`, EgoVLP's default, or `interp`) in place."""
    have = state_dict["temporal_embed"]
    frames = have.shape[1]
    if frames > want_frames:
        state_dict["temporal_embed"] = have[:, :want_frames]
        return [f"temporal_embed sliced from {frames} to {want_frames} frames"]
    if frames == want_frames:
        return []
    if temporal_fix == "zeros":
        new = have.new_zeros(have.shape[0], want_frames, have.shape[2])
        new[:, :frames] = have
    elif temporal_fix == "interp":
        new = F.interpolate(
            have.float()[None], size=(want_frames, have.shape[2]), mode="bilinear", align_corners=True
        )[0]
    else:
        raise ValueError(f"`temporal_fix` must be 'zeros' or 'interp', got {temporal_fix!r}")
    state_dict["temporal_embed"] = new
    return [f"temporal_embed {temporal_fix}-inflated from {frames} to {want_frames} frames"]
