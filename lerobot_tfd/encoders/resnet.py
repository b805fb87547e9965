"""The R3M family: torchvision ResNet-18/34/50 with the classifier removed.

R3M (Nair et al., CoRL 2022; facebookresearch/r3m `r3m/models/models_r3m.py`) keeps a torchvision ResNet as
`convnet` with `fc = Identity()`, so its embedding is the avg-pooled layer4 (512 / 512 / 2048-d). The same
attribute name is kept here so R3M's `module.convnet.*` keys load after stripping `module.`.

R3M's module takes float images in [0, 255] and normalises inside (`forward_r3m` reproduces that call);
the package's `TFDEncoder` takes uint8 or [0, 1] images and hands this module normalised ones.

Checkpoints imported (`checkpoint_layout`): R3M's own `~/.r3m/r3m_{18,34,50}/model.pt`,
`torch.load(f)["r3m"]`, a DataParallel state dict with `module.convnet.*` keys plus a language head
(`module.lang_enc.*`, `module.lang_rew.*`) that is dropped; the TFD authors' fine-tuned ResNet (`r3m88.pth`:
flat, `module.video_model.*`, decoder keys dropped); a plain torchvision ResNet state dict (ImageNet weights;
`fc.*` dropped).
"""

from __future__ import annotations

from collections.abc import Mapping

import torchvision
from torch import Tensor, nn
from torchvision.transforms import v2

from lerobot_tfd.encoders.base import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    Backbone,
    BackboneSpec,
    CamLayer,
    CheckpointLayout,
)

_RESNETS = {18: torchvision.models.resnet18, 34: torchvision.models.resnet34, 50: torchvision.models.resnet50}
_R3M_REF = "facebookresearch/r3m r3m/models/models_r3m.py (Resize(256), CenterCrop(224), ImageNet Normalize)"


class R3MResNet(Backbone):
    """torchvision ResNet as R3M holds it.

    Args:
        depth: 18, 34 or 50.
    """

    family = "r3m"
    variants = (
        BackboneSpec("r3m-resnet18", family, {"depth": 18}, 512, reference=_R3M_REF),
        BackboneSpec("r3m-resnet34", family, {"depth": 34}, 512, reference=_R3M_REF),
        BackboneSpec("r3m-resnet50", family, {"depth": 50}, 2048, reference=_R3M_REF),
    )
    kind = "an R3M / torchvision ResNet"
    card_description = (
        "R3M ResNet (Nair et al., *R3M: A Universal Visual Representation for Robot Manipulation*, CoRL 2022)"
    )
    checkpoint_layout = CheckpointLayout(
        containers=("r3m", "state_dict"),
        wrappers=("convnet.", "video_model."),
        target_prefix="convnet.",
        markers=("layer1.0.conv1.weight",),
        own_container="r3m",
        foreign=("lang_enc.", "lang_rew."),
    )
    cam_layer_name = "convnet.layer4[-1]"  # the layer the paper's Grad-CAM used
    feature_module = "convnet.layer4"
    # conv1, maxpool, layer2, layer3, layer4 each halve, padded (ceil): any side >= 32, the map side / 32
    stride = 32
    dense_is_conv_map = True

    def __init__(self, depth: int = 18) -> None:
        super().__init__()
        if depth not in _RESNETS:
            raise ValueError(f"`depth` must be one of {sorted(_RESNETS)}, got {depth=}")
        self.depth = depth
        self.convnet = _RESNETS[depth](weights=None)
        self.embed_dim = self.convnet.fc.in_features  # 512 (18/34) or 2048 (50)
        self.convnet.fc = nn.Identity()

    @classmethod
    def build(cls, spec: BackboneSpec, image_size: int, num_frames: int) -> R3MResNet:
        return cls(**spec.arch)  # a ResNet takes any input size and no frame count

    def forward_features(self, x: Tensor) -> Tensor:
        """Normalised images (N, 3, H, W) -> the layer4 map (N, C, h, w)."""
        net = self.convnet
        x = net.maxpool(net.relu(net.bn1(net.conv1(x))))
        return net.layer4(net.layer3(net.layer2(net.layer1(x))))

    def encode_frames(self, x: Tensor) -> tuple[Tensor, Tensor]:
        fmap = self.forward_features(x)  # (N, C, h, w)
        glob = self.convnet.avgpool(fmap).flatten(1)  # (N, C), as torchvision's forward
        dense = fmap.flatten(2).transpose(1, 2)  # (N, h*w, C)
        return glob, dense

    def forward_r3m(self, obs: Tensor) -> Tensor:
        """R3M's own call: float images in [0, 255], (N, 3, H, W); resized and cropped unless 224x224.

        Mirrors `R3M.forward` (models_r3m.py): `/255`, then Resize(256) + CenterCrop(224) when the input is
        not 3x224x224, then ImageNet normalisation, then the ResNet.
        """
        obs = obs.float() / 255.0
        if tuple(obs.shape[1:]) != (3, 224, 224):
            obs = v2.functional.center_crop(v2.functional.resize(obs, [256], antialias=True), [224])
        obs = v2.functional.normalize(obs, list(IMAGENET_MEAN), list(IMAGENET_STD))
        return self.convnet(obs)

    def cam_layer(self, grid: tuple[int, int]) -> CamLayer:
        """The output of the last block of `convnet.layer4`, already a (N, C, h, w) map."""
        return self.convnet.layer4[-1], None, self.cam_layer_name

    @classmethod
    def checkpoint_size_hint(cls, state_dict: Mapping[str, Tensor], spec: BackboneSpec) -> str:
        depth = _resnet_depth([k.removeprefix(cls.checkpoint_layout.target_prefix) for k in state_dict])
        if depth and depth != spec.arch.get("depth"):
            names = [v.name for v in cls.variants if v.arch.get("depth") == depth]
            use = f": use backbone {names[0]!r}" if names else " (no such R3M backbone)"
            return f"; the file holds a ResNet-{depth}{use}"
        return ""


def _resnet_depth(keys: list[str]) -> int | None:
    """The torchvision ResNet depth a set of `layerX.Y...` keys belongs to."""
    blocks = {k.split(".")[1] for k in keys if k.startswith("layer3.")}
    bottleneck = any(".conv3." in k for k in keys)
    return {(2, False): 18, (6, False): 34, (6, True): 50, (23, True): 101, (36, True): 152}.get(
        (len(blocks), bottleneck)
    )
