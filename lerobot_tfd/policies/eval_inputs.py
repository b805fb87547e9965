"""What an env hands a policy that differs from its training data, met the same way by every TFD policy.

* another view than the one trained on (`ViewCheck`): the package's env plugins tag each observation with its
  view (`lerobot_tfd.envs.views`); the check warns loudly once per view, or raises (`view_mismatch=error`);
* camera frames of another size (`ImageFitter`): resized and centre-cropped to the training size, with one
  warning per camera.
"""

from __future__ import annotations

import logging
from typing import Any

from torch import Tensor
from torchvision.transforms import v2

from lerobot_tfd.envs import views

logger = logging.getLogger(__name__)


class ViewCheck:
    """Called with an observation's `info` on every `select_action`: the view it names against the policy's
    training views (`config.train_suite`, `config.train_views`), as `config.view_mismatch` says."""

    def __init__(self, config: Any) -> None:
        self.config = config
        self._checked: set[tuple] = set()

    def __call__(self, info: Any) -> None:
        """Warn loudly once per evaluated view that is not the one trained on, or raise on every call
        (`view_mismatch=error`); see `lerobot_tfd.envs.views`."""
        tag = info.get(views.INFO_KEY) if isinstance(info, dict) else None
        if not tag or self.config.view_mismatch == "ignore":
            return
        seen = tuple(sorted(tag.items()))
        if seen in self._checked:
            return
        message = views.view_mismatch(self.config.train_suite, self.config.train_views, tag)
        if message is not None and self.config.view_mismatch == "error":
            raise ValueError(f"{message} (--policy.view_mismatch=warn only warns)")
        self._checked.add(seen)
        if message is None:
            return
        bar = "!" * 100
        tail = "Set --policy.view_mismatch=error to stop here, or ignore to silence this."
        logger.warning("\n%s\n%s %s\n%s", bar, message, tail, bar)


class ImageFitter:
    """Called with a camera key and its images: the images at the size the policy was trained on
    (`config.input_features[key]`)."""

    def __init__(self, config: Any) -> None:
        self.config = config
        self._warned: set[str] = set()

    def __call__(self, key: str, images: Tensor) -> Tensor:
        """Images (B, 3, H, W) of another size than the training data's are resized (and centre-cropped to
        the training aspect ratio) to the training size, so the encoder sees them as it saw the training
        frames."""
        _, height, width = self.config.input_features[key].shape
        if tuple(images.shape[-2:]) == (height, width):
            return images
        h_in, w_in = images.shape[-2:]
        if key not in self._warned:
            self._warned.add(key)
            aspect = " and aspect ratio" if h_in * width != w_in * height else ""
            logger.warning(
                "%s: camera `%s` gives %dx%d images but the policy was trained on %dx%d ones; they are "
                "resized (size%s differ) -- expect a drop if the views differ",
                self.config.type,
                key,
                h_in,
                w_in,
                height,
                width,
                aspect,
            )
        scale = max(height / h_in, width / w_in)
        resized = v2.functional.resize(
            images, [max(height, round(h_in * scale)), max(width, round(w_in * scale))], antialias=True
        )
        return v2.functional.center_crop(resized, [height, width])
