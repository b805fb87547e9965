"""The MVP family: timm VisionTransformer at MVP's three sizes.

MVP (Xiao, Radosavovic et al.; ir413/mvp `mvp/backbones/vit.py`) subclasses timm's VisionTransformer with
patch 16, MLP ratio 4, qkv bias and LayerNorm eps 1e-6: ViT-S/16 (384-d, 12 blocks, **12 heads**), ViT-B/16
(768, 12, 12) and ViT-L/16 (1024, 24, 16; released at 256 pixels). Its embedding is the CLS token after the
final norm.

Departure from MVP: MVP's `extract_feat` ends in `x[:, 0].detach()`, so no gradient ever reaches the encoder.
The TFD fine-tunes the encoder, so this module uses timm's `forward_features` and keeps the graph.
MVP normalises outside the model (/255, ImageNet mean/std); `TFDEncoder` does that before calling here.

Checkpoints imported (`checkpoint_layout`): the `mvp.load(name)` files, `["model"]` (or a flat dict) with timm
ViT keys; MAE decoder keys (`decoder_*`, `mask_token`) and classifier heads are dropped. `pos_embed` is
resampled when the model runs at another image size than the checkpoint.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import partial

from timm.models.vision_transformer import VisionTransformer
from torch import Tensor, nn

from lerobot_tfd.encoders.base import (
    Backbone,
    BackboneSpec,
    CamLayer,
    CheckpointLayout,
    embed_width_hint,
    resample_pos_embed,
    tokens_to_grid,
)

_MVP_REF = "ir413/mvp mvp/backbones/vit.py + model_zoo.py (ViT-L is the 256-pixel `vitl-256-mae-egosoup`)"


class MVPViT(Backbone):
    """timm ViT as MVP builds it, held as `vit` (MVP's checkpoint keys load into it unchanged).

    Args:
        embed_dim, depth, num_heads: the size (see `variants`).
        img_size: the square input side; sets the grid of `pos_embed`.
    """

    family = "mvp"
    variants = (
        # MVP's ViT-S uses 12 heads of width 32 (timm's vit_small uses 6): mvp/backbones/vit.py::vit_s16.
        BackboneSpec(
            "mvp-vits16", family, {"embed_dim": 384, "depth": 12, "num_heads": 12}, 384, reference=_MVP_REF
        ),
        BackboneSpec(
            "mvp-vitb16", family, {"embed_dim": 768, "depth": 12, "num_heads": 12}, 768, reference=_MVP_REF
        ),
        BackboneSpec(
            "mvp-vitl16",
            family,
            {"embed_dim": 1024, "depth": 24, "num_heads": 16},
            1024,
            input_size=256,
            resize_size=292,
            crop_size=256,
            reference=_MVP_REF,
        ),
    )
    kind = "an MVP ViT"
    card_description = (
        "MVP ViT (Xiao, Radosavovic et al., *Masked Visual Pre-training for Motor Control*, 2022)"
    )
    checkpoint_layout = CheckpointLayout(
        containers=("model", "state_dict"),
        wrappers=("video_model.",),
        target_prefix="vit.",
        markers=("blocks.0.attn.qkv.weight",),
        foreign=("mask_token",),
    )
    cam_layer_name = "vit.blocks[-1].norm1"  # the patch tokens entering the last block's attention
    feature_module = "vit.norm"  # the final norm: CLS and patch tokens
    patch_size = 16

    def __init__(
        self, embed_dim: int = 384, depth: int = 12, num_heads: int = 12, img_size: int = 224
    ) -> None:
        super().__init__()
        self.check_image_size(img_size, type(self).__name__)
        self.embed_dim = embed_dim
        self.img_size = img_size
        self.vit = VisionTransformer(
            img_size=img_size,
            patch_size=self.patch_size,
            embed_dim=embed_dim,
            depth=depth,
            num_heads=num_heads,
            mlp_ratio=4.0,
            qkv_bias=True,
            norm_layer=partial(nn.LayerNorm, eps=1e-6),
            num_classes=0,
            global_pool="token",
        )

    @classmethod
    def build(cls, spec: BackboneSpec, image_size: int, num_frames: int) -> MVPViT:
        return cls(**spec.arch, img_size=image_size)

    def forward_features(self, x: Tensor) -> Tensor:
        """Normalised images (N, 3, H, W) -> all tokens after the final norm (N, 1 + P, D), CLS first."""
        return self.vit.forward_features(x)

    def encode_frames(self, x: Tensor) -> tuple[Tensor, Tensor]:
        tokens = self.forward_features(x)  # (N, 1 + P, D)
        return tokens[:, 0], tokens[:, self.vit.num_prefix_tokens :]

    def cam_layer(self, grid: tuple[int, int]) -> CamLayer:
        """The last block's `norm1`, prefix tokens dropped and the patches reshaped to the grid."""
        return (
            self.vit.blocks[-1].norm1,
            tokens_to_grid(grid, self.vit.num_prefix_tokens),
            self.cam_layer_name,
        )

    @classmethod
    def checkpoint_size_hint(cls, state_dict: Mapping[str, Tensor], spec: BackboneSpec) -> str:
        return embed_width_hint(cls, state_dict, spec, f"{cls.checkpoint_layout.target_prefix}pos_embed")

    @classmethod
    def adapt_checkpoint(
        cls, state_dict: dict[str, Tensor], target: Mapping[str, Tensor], temporal_fix: str = "zeros"
    ) -> list[str]:
        return resample_pos_embed(
            state_dict, target, "pos_embed", f"{cls.checkpoint_layout.target_prefix}pos_embed"
        )
