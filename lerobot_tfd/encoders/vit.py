"""MVP's backbones: timm VisionTransformer at MVP's three sizes.

MVP (Xiao, Radosavovic et al.; ir413/mvp `mvp/backbones/vit.py`) subclasses timm's VisionTransformer with
patch 16, MLP ratio 4, qkv bias and LayerNorm eps 1e-6: ViT-S/16 (384-d, 12 blocks, **12 heads**), ViT-B/16
(768, 12, 12) and ViT-L/16 (1024, 24, 16; released at 256 pixels). Its embedding is the CLS token after the
final norm.

Departure from MVP: MVP's `extract_feat` ends in `x[:, 0].detach()`, so no gradient ever reaches the encoder.
The TFD fine-tunes the encoder, so this module uses timm's `forward_features` and keeps the graph.
MVP normalises outside the model (/255, ImageNet mean/std); `TFDEncoder` does that before calling here.
"""

from __future__ import annotations

from functools import partial

from timm.models.vision_transformer import VisionTransformer
from torch import Tensor, nn

from lerobot_tfd.encoders.base import Backbone

PATCH_SIZE = 16


class MVPViT(Backbone):
    """timm ViT as MVP builds it, held as `vit` (MVP's checkpoint keys load into it unchanged).

    Args:
        embed_dim, depth, num_heads: the size (see `registry.BACKBONES`).
        img_size: the square input side; sets the grid of `pos_embed`.
    """

    def __init__(
        self, embed_dim: int = 384, depth: int = 12, num_heads: int = 12, img_size: int = 224
    ) -> None:
        super().__init__()
        if img_size % PATCH_SIZE:
            raise ValueError(f"`img_size` must be a multiple of the patch size {PATCH_SIZE}, got {img_size=}")
        self.embed_dim = embed_dim
        self.img_size = img_size
        self.vit = VisionTransformer(
            img_size=img_size,
            patch_size=PATCH_SIZE,
            embed_dim=embed_dim,
            depth=depth,
            num_heads=num_heads,
            mlp_ratio=4.0,
            qkv_bias=True,
            norm_layer=partial(nn.LayerNorm, eps=1e-6),
            num_classes=0,
            global_pool="token",
        )

    @property
    def feature_info(self) -> list[dict]:
        return [{"module": "vit.norm", "num_chs": self.embed_dim, "reduction": PATCH_SIZE}]

    def grid_size(self, image_size: int) -> tuple[int, int]:
        return image_size // PATCH_SIZE, image_size // PATCH_SIZE

    def forward_frames(self, x: Tensor) -> tuple[Tensor, Tensor]:
        tokens = self.vit.forward_features(x)  # (N, 1 + P, D), after the final norm
        return tokens[:, 0], tokens[:, self.vit.num_prefix_tokens :]
