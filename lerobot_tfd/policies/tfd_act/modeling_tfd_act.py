"""`tfd_act`: LeRobot's ACT with a TFDEncoder's dense map where its ResNet layer4 map was.

    image_k --TFDEncoder (dense)--> (B, D, h, w) --1x1 conv--> (h w) tokens --> ACT's transformer --> chunk

Everything but the backbone is ACT's own code (`lerobot.policies.act.modeling_act`): the VAE, the transformer,
the 2-D sinusoidal positions (any h, w), the loss, the action queue and temporal ensembling, the optimiser
groups (the backbone's parameters, under `model.backbone`, at `optimizer_lr_backbone`). The 1x1 input
projection is sized from the encoder's width D. Saving and loading are `tfd_bc`'s: the encoder is rebuilt from
the policy's own `config.json` and `model.safetensors` (never from the network or the original encoder
directory), the weights' content hash is checked, and a checkpoint missing any backbone tensor is refused.
"""

from __future__ import annotations

from typing import Any

from lerobot.policies.act.modeling_act import ACT, ACTPolicy, ACTTemporalEnsembler
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import nn

from lerobot_tfd.policies.backbone_host import DenseMapBackbone
from lerobot_tfd.policies.card import encoder_card_section, model_card
from lerobot_tfd.policies.prepare import prepare_config
from lerobot_tfd.policies.saving import HashCheckedSaving
from lerobot_tfd.policies.tfd_act.configuration_tfd_act import TFDACTConfig


class TFDACT(ACT):
    """ACT's network with `backbone` (a `DenseMapBackbone`) for its ResNet."""

    def __init__(self, config: TFDACTConfig, backbone: DenseMapBackbone) -> None:
        super().__init__(
            config
        )  # builds an untrained torchvision ResNet (no weights: nothing downloaded) ...
        self.backbone = backbone  # ... which the encoder replaces, with the projection sized from its width
        self.encoder_img_feat_input_proj = nn.Conv2d(backbone.channels, config.dim_model, kernel_size=1)


class TFDACTPolicy(HashCheckedSaving, ACTPolicy):
    """ACT over a TFDEncoder (see the module docstring)."""

    config_class = TFDACTConfig
    name = "tfd_act"
    required_prefixes = ("model.backbone.",)

    def __init__(self, config: TFDACTConfig, **kwargs: Any) -> None:
        """`kwargs` from LeRobot's factory: `dataset_meta` (the training data's metadata) gives the views the
        policy is trained on; `prepare_config` fills in the config's derived fields and validates its
        features."""
        PreTrainedPolicy.__init__(self, config)  # ACTPolicy's own __init__ would build a second ACT
        self.config = config
        encoder = prepare_config(config, kwargs.get("dataset_meta"), embeddings_ok=False)
        self.model = TFDACT(config, DenseMapBackbone(encoder, freeze=config.freeze_encoder))
        if config.temporal_ensemble_coeff is not None:
            self.temporal_ensembler = ACTTemporalEnsembler(config.temporal_ensemble_coeff, config.chunk_size)
        self.reset()

    @property
    def encoder(self) -> nn.Module:
        """The TFDEncoder (inside `model.backbone`)."""
        return self.model.backbone.encoder

    def generate_model_card(self, *args: Any, **kwargs: Any) -> Any:
        """LeRobot's card with a section naming the visual encoder (`policies.card`)."""
        cfg = self.config
        h, w = self.model.backbone.grid
        details = [
            f"- ACT's vision backbone: the encoder's dense map ({self.encoder.embed_dim} x {h} x {w} per "
            "camera)",
            f"- trained with the policy: {'no (frozen)' if cfg.freeze_encoder else 'yes'} "
            f"(learning rate {cfg.optimizer_lr_backbone} when trained; BatchNorm frozen)",
        ]
        section = encoder_card_section(cfg, self.encoder.embed_dim, details)
        return model_card(self, section, *args, **kwargs)
