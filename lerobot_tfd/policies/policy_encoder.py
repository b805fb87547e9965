"""A policy's visual encoder: built from what `--policy.encoder` names, or rebuilt offline from its config.

    encoder, config.resolved_encoder = build_encoder(config)    # a new policy, or a saved one being loaded
    with loading_saved_policy():                                 # what `from_pretrained` wraps its build in
        ...

A new policy's encoder comes from `config.encoder` -- a backbone name, a saved TFDEncoder directory (or a
`lerobot-tfd-train` output), or a Hub id -- with `config.encoder_weights` (an original checkpoint for a
backbone name, or `random`) at `config.encoder_image_size`. A backbone that would be randomly initialised
because no weights were given and none install with the package is refused (`MissingWeightsError`, naming
`--policy.encoder_weights`): a frozen random encoder is a silent mistake unless asked for with
`--policy.encoder_weights=random`. What the encoder resolved to goes into `config.resolved_encoder`.

A saved policy's encoder is rebuilt from `config.resolved_encoder` alone, with random weights that
`model.safetensors` then overwrites -- never from the network or the original checkpoint. Any config with
the fields `encoder`, `encoder_weights`, `encoder_image_size`, `resolved_encoder` (and `type`) works.
"""

from __future__ import annotations

import contextvars
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from lerobot_tfd.encoders import TFDEncoder, load_encoder
from lerobot_tfd.encoders.tfd_encoder import RANDOM_WEIGHTS

# Set while `from_pretrained` builds a policy: its encoder is then rebuilt from `config.resolved_encoder`.
_LOADING_SAVED_POLICY = contextvars.ContextVar("tfd_loading_saved_policy", default=False)

# `resolved_encoder` holds the TFDEncoder's constructor arguments, plus this key when the weights are random
# on purpose (`--policy.encoder_weights=random`).
WEIGHTS_KEY = "weights"
_REQUIRED = ("backbone", "image_size")


@contextmanager
def loading_saved_policy() -> Iterator[None]:
    """Within it, `build_encoder` rebuilds the encoder from the saved config (see the module docstring)."""
    token = _LOADING_SAVED_POLICY.set(True)
    try:
        yield
    finally:
        _LOADING_SAVED_POLICY.reset(token)


def build_encoder(config: Any) -> tuple[TFDEncoder, dict]:
    """(the policy's encoder, the `resolved_encoder` record that rebuilds it) -- see the module docstring."""
    if _LOADING_SAVED_POLICY.get():
        saved = saved_encoder_args(config)
        return TFDEncoder(**{k: v for k, v in saved.items() if k != WEIGHTS_KEY}), saved
    encoder = load_encoder(
        config.encoder,
        weights=config.encoder_weights,
        image_size=config.encoder_image_size,
        require_weights=True,
        weights_option="policy.encoder_weights",
    )
    resolved = encoder.constructor_args()
    if config.encoder_weights == RANDOM_WEIGHTS:
        resolved[WEIGHTS_KEY] = RANDOM_WEIGHTS
    return encoder, resolved


def random_on_purpose(resolved: dict | None) -> bool:
    """Whether a `resolved_encoder` record is of weights made random on purpose (`encoder_weights=random`)."""
    return (resolved or {}).get(WEIGHTS_KEY) == RANDOM_WEIGHTS


def saved_encoder_args(config: Any) -> dict:
    """The record that rebuilds a saved policy's encoder exactly (`config.resolved_encoder`); a clear refusal
    when config.json lost it -- never an encoder rebuilt at another size."""
    saved = config.resolved_encoder or {}
    missing = [k for k in _REQUIRED if saved.get(k) is None]
    if missing:
        field = "`resolved_encoder`" if not saved else f"`resolved_encoder.{missing[0]}`"
        raise ValueError(
            f"config.json of this {config.type} policy has no {field}: its encoder cannot be rebuilt exactly "
            "(the weights in model.safetensors fit one architecture and image size). Repair it by writing "
            'the encoder\'s `"resolved_encoder": {"backbone": ..., "image_size": ..., "num_frames": ...}` '
            "into config.json -- the values are in the config.json of the encoder the policy was trained on "
            "(or of the lerobot-train run's checkpoint) -- or train and save the policy again"
        )
    if config.encoder_image_size is not None and config.encoder_image_size != saved["image_size"]:
        raise ValueError(
            f"config.json of this {config.type} policy is inconsistent: `encoder_image_size` is "
            f"{config.encoder_image_size} but `resolved_encoder.image_size` is {saved['image_size']}"
        )
    return saved
