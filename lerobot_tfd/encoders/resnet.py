"""R3M's backbones: torchvision ResNet-18/34/50 with the classifier removed.

R3M (Nair et al., CoRL 2022; facebookresearch/r3m `r3m/models/models_r3m.py`) keeps a torchvision ResNet as
`convnet` with `fc = Identity()`, so its embedding is the avg-pooled layer4 (512 / 512 / 2048-d). The same
attribute name is kept here so R3M's `module.convnet.*` keys load after stripping `module.`.

R3M's module takes float images in [0, 255] and normalises inside (`forward_r3m` reproduces that call);
the package's `TFDEncoder` takes uint8 or [0, 1] images and hands this module normalised ones.
"""

from __future__ import annotations

import torchvision
from torch import Tensor, nn
from torchvision.transforms import v2

from lerobot_tfd.encoders.base import Backbone, ceil_halvings
from lerobot_tfd.encoders.registry import IMAGENET_MEAN, IMAGENET_STD

_RESNETS = {18: torchvision.models.resnet18, 34: torchvision.models.resnet34, 50: torchvision.models.resnet50}


class R3MResNet(Backbone):
    """torchvision ResNet as R3M holds it.

    Args:
        depth: 18, 34 or 50.
    """

    def __init__(self, depth: int = 18) -> None:
        super().__init__()
        if depth not in _RESNETS:
            raise ValueError(f"`depth` must be one of {sorted(_RESNETS)}, got {depth=}")
        self.depth = depth
        self.convnet = _RESNETS[depth](weights=None)
        self.embed_dim = self.convnet.fc.in_features  # 512 (18/34) or 2048 (50)
        self.convnet.fc = nn.Identity()

    @property
    def feature_info(self) -> list[dict]:
        return [{"module": "convnet.layer4", "num_chs": self.embed_dim, "reduction": 32}]

    def grid_size(self, image_size: int) -> tuple[int, int]:
        side = ceil_halvings(image_size, 5)  # conv1, maxpool, layer2, layer3, layer4 each halve (ceil)
        return side, side

    def forward_feature_map(self, x: Tensor) -> Tensor:
        """Normalised images (N, 3, H, W) -> the layer4 map (N, C, h, w)."""
        net = self.convnet
        x = net.maxpool(net.relu(net.bn1(net.conv1(x))))
        return net.layer4(net.layer3(net.layer2(net.layer1(x))))

    def forward_frames(self, x: Tensor) -> tuple[Tensor, Tensor]:
        fmap = self.forward_feature_map(x)  # (N, C, h, w)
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
