"""`tfd_diffusion`: LeRobot's Diffusion Policy with a TFDEncoder's dense map where its ResNet map was.

    image_k --(resize, crop)--> TFDEncoder (dense) --> (B, D, h, w) --SpatialSoftmax--> keypoints --Linear-->

Everything but the image encoder's backbone is Diffusion's own code (`lerobot.policies.diffusion`): the
spatial softmax (sized from the encoder's map), the conditional U-Net, the noise scheduler, the observation
and action queues, the loss. One image encoder per camera (`use_separate_rgb_encoder_per_camera`, each
starting from the same encoder weights) or one for all; a frozen encoder is one for all. The backbone's
parameters get their own learning-rate group (`optimizer_lr_backbone`). Saving and loading are `tfd_bc`'s
(the encoder rebuilt from the policy's own files; a checkpoint missing an image-encoder tensor is refused).
"""

from __future__ import annotations

import copy
from typing import Any

import torch
import torchvision
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.policies.diffusion.modeling_diffusion import DiffusionModel, DiffusionPolicy, SpatialSoftmax
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor, nn

from lerobot_tfd.compat import diffusion_resize_shape
from lerobot_tfd.encoders import TFDEncoder
from lerobot_tfd.policies.backbone_host import DenseMapBackbone
from lerobot_tfd.policies.card import encoder_card_section, model_card
from lerobot_tfd.policies.prepare import prepare_config
from lerobot_tfd.policies.saving import HashCheckedSaving
from lerobot_tfd.policies.tfd_diffusion.configuration_tfd_diffusion import TFDDiffusionConfig


class TFDRgbEncoder(nn.Module):
    """Diffusion's `DiffusionRgbEncoder` with a `DenseMapBackbone`: (resize,) crop (random in training when
    `crop_is_random`, centre otherwise), the encoder's map, spatial softmax, Linear + ReLU."""

    def __init__(self, config: TFDDiffusionConfig, backbone: DenseMapBackbone) -> None:
        super().__init__()
        resize = diffusion_resize_shape(config)
        self.resize = torchvision.transforms.Resize(resize) if resize is not None else None
        self.do_crop = config.crop_shape is not None
        if self.do_crop:
            self.center_crop = torchvision.transforms.CenterCrop(config.crop_shape)
            random = config.crop_is_random
            self.maybe_random_crop = torchvision.transforms.RandomCrop(config.crop_shape) if random else None
        self.backbone = backbone
        h, w = backbone.grid
        self.pool = SpatialSoftmax((backbone.channels, h, w), num_kp=config.spatial_softmax_num_keypoints)
        self.feature_dim = config.spatial_softmax_num_keypoints * 2
        self.out = nn.Linear(config.spatial_softmax_num_keypoints * 2, self.feature_dim)
        self.relu = nn.ReLU()

    def forward(self, x: Tensor) -> Tensor:
        """(B, 3, H, W) images in [0, 1] -> (B, feature_dim)."""
        if self.resize is not None:
            x = self.resize(x)
        if self.do_crop:
            crop = self.maybe_random_crop if self.training and self.maybe_random_crop else self.center_crop
            x = crop(x)
        keypoints = self.pool(self.backbone(x)["feature_map"])
        return self.relu(self.out(torch.flatten(keypoints, start_dim=1)))


class TFDDiffusionModel(DiffusionModel):
    """Diffusion's network with `TFDRgbEncoder`s for its image encoders (the same feature width, so the U-Net
    is Diffusion's own)."""

    def __init__(self, config: TFDDiffusionConfig, encoder: TFDEncoder) -> None:
        # Diffusion's own __init__ builds untrained torchvision encoders (no weights), replaced here, after a
        # dry run of each on the image shape in training mode -- which BatchNorm refuses for a map of one cell
        # (images under 64 px): it is built for a stand-in of the config with 64-px images and no crop (the
        # encoders' output width, hence the U-Net, does not depend on the image size)
        super().__init__(_stand_in(config))
        self.config = config
        n = len(config.image_features)

        def rgb(i: int) -> TFDRgbEncoder:
            own = encoder if i == 0 else copy.deepcopy(encoder)
            return TFDRgbEncoder(config, DenseMapBackbone(own, freeze=config.freeze_encoder))

        if config.use_separate_rgb_encoder_per_camera:
            self.rgb_encoder = nn.ModuleList([rgb(i) for i in range(n)])
        else:
            self.rgb_encoder = rgb(0)


def _stand_in(config: TFDDiffusionConfig) -> TFDDiffusionConfig:
    stand_in = copy.deepcopy(config)
    stand_in.input_features = {
        k: PolicyFeature(f.type, (3, 64, 64)) if f.type is FeatureType.VISUAL else f
        for k, f in config.input_features.items()
    }
    stand_in.crop_shape = None
    if diffusion_resize_shape(stand_in) is not None:
        stand_in.resize_shape = None
    return stand_in


class TFDDiffusionPolicy(HashCheckedSaving, DiffusionPolicy):
    """Diffusion Policy over a TFDEncoder (see the module docstring)."""

    config_class = TFDDiffusionConfig
    name = "tfd_diffusion"
    required_prefixes = ("diffusion.rgb_encoder.",)

    def __init__(self, config: TFDDiffusionConfig, **kwargs: Any) -> None:
        """`kwargs` from LeRobot's factory: `dataset_meta` gives the views the policy is trained on."""
        PreTrainedPolicy.__init__(self, config)  # DiffusionPolicy's own __init__ would build a second model
        self.config = config
        encoder = prepare_config(config, kwargs.get("dataset_meta"), embeddings_ok=False)
        config.check_crop_fits(encoder.image_size)
        self._queues: dict[str, Any] = {}
        self.diffusion = TFDDiffusionModel(config, encoder)
        self.reset()

    @property
    def encoders(self) -> list[TFDEncoder]:
        """The TFDEncoder of every image encoder (one when shared)."""
        rgb = self.diffusion.rgb_encoder
        return [r.backbone.encoder for r in (rgb if isinstance(rgb, nn.ModuleList) else [rgb])]

    def get_optim_params(self) -> list[dict]:
        """Diffusion's parameters in two groups: the encoders' at `optimizer_lr_backbone`, the rest."""
        backbone = {id(p) for e in self.encoders for p in e.parameters()}
        params = [p for p in self.diffusion.parameters() if p.requires_grad]
        return [
            {"params": [p for p in params if id(p) not in backbone]},
            {"params": [p for p in params if id(p) in backbone], "lr": self.config.backbone_lr},
        ]

    def generate_model_card(self, *args: Any, **kwargs: Any) -> Any:
        """LeRobot's card with a section naming the visual encoder (`policies.card`)."""
        cfg = self.config
        encoder = self.encoders[0]
        h, w = encoder.grid_size
        details = [
            f"- Diffusion's vision backbone: the encoder's dense map ({encoder.embed_dim} x {h} x {w}) into "
            f"its spatial softmax ({cfg.spatial_softmax_num_keypoints} keypoints); "
            f"{len(self.encoders)} encoder(s) for {len(cfg.image_features)} camera(s)",
            f"- trained with the policy: {'no (frozen)' if cfg.freeze_encoder else 'yes'} "
            f"(learning rate {cfg.backbone_lr} when trained; BatchNorm frozen)",
        ]
        section = encoder_card_section(cfg, encoder.embed_dim, details)
        return model_card(self, section, *args, **kwargs)
