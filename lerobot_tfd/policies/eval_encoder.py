"""The encoder as a policy runs it, with the two evaluation speed-ups (`eval_channels_last`, `eval_autocast`).

    self.eval_encoder = EvalEncoder(self.encoder, channels_last=True, autocast="bfloat16")
    with self.eval_encoder.selecting():           # select_action's prediction: channels-last, under autocast
        chunk = self.predict_action_chunk(batch)  # ... whose encoder calls go through `self.eval_encoder(x)`
    self.eval_encoder.set_layout(torch.contiguous_format)   # training and saving: the standard layout
    self.eval_encoder.reset()                               # a new episode: the low-precision copy afresh

Channels-last memory layout makes convolutional backbones ~20 % faster on a CPU (the same numbers to float
rounding). Under autocast, the convolution and linear weights would be cast to the autocast dtype on every
call (at batch 1 on a CPU, about a third of the encoder's time: 11.4 -> 8.2 ms for a ResNet-18 at 224 px
here), so `selecting` runs a copy of the encoder whose weights are stored in that dtype already; the cast is
deterministic, so the copy gives autocast's numbers exactly.

An `EvalEncoder` is a plain object, not an `nn.Module`: the copy it keeps is never in the policy's state dict.
"""

from __future__ import annotations

import copy
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
from torch import Tensor, nn

# The modules whose ops autocast runs in its lower precision with every floating argument cast (their weights
# included): the copy stores those weights cast once.
AUTOCAST_LOWP_MODULES = (
    nn.Conv1d,
    nn.Conv2d,
    nn.Conv3d,
    nn.ConvTranspose1d,
    nn.ConvTranspose2d,
    nn.ConvTranspose3d,
    nn.Linear,
)


@dataclass
class _LowPrecisionCopy:
    """The copy, and what it was made from: the encoder's layout, its tensors (held, not their ids: a freed
    tensor's id can come back on a new one) and their version counters."""

    module: nn.Module
    layout: torch.memory_format
    tensors: list[Tensor]
    versions: list[int]

    def fits(self, layout: torch.memory_format, tensors: list[Tensor], versions: list[int]) -> bool:
        return (
            self.layout == layout
            and self.versions == versions
            and len(self.tensors) == len(tensors)
            and all(a is b for a, b in zip(self.tensors, tensors, strict=True))
        )


class EvalEncoder:
    """`encoder` with its memory layout and its low-precision copy (see the module docstring).

    Args:
        encoder: the policy's encoder (a submodule of the policy; this object only refers to it).
        channels_last: switch the encoder to channels-last while selecting actions (`eval_channels_last`).
        autocast: `bfloat16` / `float16` runs the prediction under autocast in that dtype, the encoder as the
            low-precision copy (`eval_autocast`); None: full precision.
    """

    def __init__(self, encoder: nn.Module, *, channels_last: bool, autocast: str | None) -> None:
        self.encoder = encoder
        self.channels_last = channels_last
        self.dtype = getattr(torch, autocast) if autocast is not None else None
        self.layout = torch.contiguous_format
        self.active = False  # inside `selecting` with autocast on: encoder calls run the copy
        self._copy: _LowPrecisionCopy | None = None

    @property
    def lowp(self) -> nn.Module | None:
        """The low-precision copy made for this episode, if one was."""
        return self._copy.module if self._copy is not None else None

    def reset(self) -> None:
        """A new episode: the copy is made afresh at its first encoder call (a write through `.data`, which
        moves no version counter, is seen from then on)."""
        self._copy = None

    def set_layout(self, layout: torch.memory_format) -> None:
        """Convert the encoder's weights to `layout` (a no-op when they are in it)."""
        if self.layout != layout:
            # outside inference mode (LeRobot's rollout selects actions in it): the converted weights stay
            # ordinary tensors, with version counters, usable for training again
            with torch.inference_mode(False):
                self.encoder.to(memory_format=layout)
            self.layout = layout

    @contextmanager
    def selecting(self) -> Iterator[None]:
        """One prediction of `select_action`: channels-last (if asked), under autocast (if asked), over the
        whole prediction -- the policy's head included, as autocast was before the copy existed."""
        if self.channels_last:
            self.set_layout(torch.channels_last)
        if self.dtype is None:
            yield
            return
        device = next(self.encoder.parameters()).device.type
        self.active = True
        try:
            with torch.autocast(device, dtype=self.dtype):
                yield
        finally:
            self.active = False

    def __call__(self, images: Tensor) -> Tensor:
        """The encoder's output for `images` (B, 3, H, W) as it runs now (layout, copy)."""
        if self.layout == torch.channels_last and images.ndim == 4:
            images = images.contiguous(memory_format=torch.channels_last)
        encoder = self._lowp_encoder() if self.active else self.encoder
        return encoder(images)

    def _lowp_encoder(self) -> nn.Module:
        """The copy whose convolution and linear weights are stored in the autocast dtype: made at the first
        call of an episode, and within an episode again whenever the encoder's memory layout, its tensors or
        their contents change (a tensor's version counter moves on every in-place write, `load_state_dict`
        included)."""
        tensors = [*self.encoder.parameters(), *self.encoder.buffers()]
        if any(t.is_inference() for t in tensors):  # weights made under inference mode have no version
            return self.encoder  # counter to tell a change by: plain autocast, casting on every call
        versions = [t._version for t in tensors]
        if self._copy is not None and self._copy.fits(self.layout, tensors, versions):
            return self._copy.module
        with torch.inference_mode(False):
            lowp = copy.deepcopy(self.encoder)
            for module in lowp.modules():
                if isinstance(module, AUTOCAST_LOWP_MODULES):
                    for name, param in module.named_parameters(recurse=False):
                        if param.is_floating_point():
                            cast = nn.Parameter(param.detach().to(self.dtype), requires_grad=False)
                            setattr(module, name, cast)
        self._copy = _LowPrecisionCopy(lowp, self.layout, tensors, versions)
        return lowp
