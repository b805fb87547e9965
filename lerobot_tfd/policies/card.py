"""The model card of a TFD policy: LeRobot's card (`compat.lerobot_model_card`) with a "Visual encoder"
section, and the Hub tags that name the encoder (`encoder_tags`, which LeRobot puts in the card's metadata --
on LeRobot 0.7 the pushed card is rendered from the config alone, so the tags are what it shows of the
encoder)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from lerobot_tfd.compat import lerobot_model_card
from lerobot_tfd.policies.policy_encoder import random_on_purpose

RANDOM_WEIGHTS_NOTE = "randomly initialised, on purpose: --policy.encoder_weights=random"
RANDOM_WEIGHTS_TAG = "tfd-encoder-random-weights"


def model_card(policy: Any, section: str, *args: Any, **kwargs: Any) -> Any:
    """LeRobot's card for `policy` (the arguments LeRobot passes to `generate_model_card`) plus `section`."""
    card = lerobot_model_card(policy, *args, **kwargs)
    card.text = card.text.rstrip() + "\n" + section + "\n"
    return card


def encoder_card_section(config: Any, embed_dim: int, details: Sequence[str] = ()) -> str:
    """The card's "Visual encoder" section (Markdown): the encoder as `config.resolved_encoder` records it,
    then the policy's own `details` lines (how it uses the encoder)."""
    enc = config.resolved_encoder or {}
    fine = enc.get("fine_tuning") or {}
    if random_on_purpose(enc):
        weights = f"- weights: {RANDOM_WEIGHTS_NOTE}"
    else:
        weights = f"- source checkpoint: `{enc.get('source_checkpoint') or 'none'}`"
    tuned = ", ".join(f"{k}: {v}" for k, v in fine.items() if not isinstance(v, dict))
    lines = [
        "",
        "## Visual encoder",
        "",
        f"- encoder: `{config.encoder}` (backbone `{enc.get('backbone')}`, image size "
        f"{enc.get('image_size')}, embedding width {embed_dim} per camera)",
        weights,
        f"- fine-tuned with the Task Fusion Decoder: {f'yes ({tuned})' if fine else 'no'}",
        *details,
        "",
        "Trained with [lerobot_tfd](https://github.com/lerobot-tfd/lerobot_tfd) "
        f"(`--policy.type={config.type}`); install it (`pip install lerobot_policy_tfd`) to load this policy "
        "with `--policy.path`.",
    ]
    return "\n".join(lines)


def encoder_tags(config: Any) -> list[str]:
    """Hub tags naming a policy's encoder (from `config.resolved_encoder`)."""
    enc = config.resolved_encoder or {}
    tags = ["lerobot_tfd", f"tfd-encoder-{enc.get('backbone')}"]
    if enc.get("fine_tuning"):
        tags.append(f"tfd-fine-tuned-{enc['fine_tuning'].get('tasks', 'all')}")
    if random_on_purpose(enc):
        tags.append(RANDOM_WEIGHTS_TAG)
    return tags
