"""The model card written next to every saved `TFDEncoder` (README.md on the Hub)."""

from __future__ import annotations

from typing import Any

from lerobot_tfd.encoders.registry import get_backbone_spec, get_family

_CITATION = """@article{huo2023human,
  title   = {Human-oriented Representation Learning for Robotic Manipulation},
  author  = {Huo, Mingxiao and Ding, Mingyu and Xu, Chenfeng and Tian, Thomas and Zhu, Xinghao and Mu, Yao
             and Sun, Lingfeng and Tomizuka, Masayoshi and Zhan, Wei},
  journal = {arXiv preprint arXiv:2310.03023},
  year    = {2023}
}"""


def _fine_tuning_section(fine_tuning: dict | None) -> str:
    if not fine_tuning:
        return (
            "Not fine-tuned by lerobot_tfd: these are the backbone's weights as imported (or a random "
            "initialisation when no source checkpoint is named above)."
        )
    lines = [
        "Fine-tuned with the Task Fusion Decoder (`lerobot-tfd-train`); the decoder was dropped afterwards.",
        "",
    ]
    lines += ["| field | value |", "|---|---|"]
    for key, value in fine_tuning.items():
        if isinstance(value, dict):
            value = ", ".join(f"{k}: {_fmt(v)}" for k, v in value.items())
        lines.append(f"| {key} | {_fmt(value)} |")
    return "\n".join(lines)


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value).replace("|", "\\|")


def render_encoder_card(card_yaml: str, config: dict[str, Any]) -> str:
    """Markdown model card for an encoder whose `config.json` is `config`."""
    description = get_family(get_backbone_spec(config["backbone"]).family).card_description
    pre = config["preprocessing"]
    side = f"{pre['image_size']}x{pre['image_size']}"
    preprocessing = (
        f"shorter side to {pre['resize_shorter_side']}, centre crop {pre['center_crop']}, {side}, mean "
        f"{pre['mean']}, std {pre['std']} (skipped resize when the input is already {side})"
    )
    source = config.get("source_checkpoint") or "none (random initialisation)"
    return f"""---
{card_yaml}
---

# TFDEncoder: `{config["backbone"]}`

A visual encoder for robot learning, packaged by [lerobot_tfd](https://github.com/lerobot-tfd/lerobot_tfd):
{description}, with its preprocessing built in.

| | |
|---|---|
| backbone | `{config["backbone"]}` |
| embedding width D | {config["embed_dim"]} |
| input | {pre["input"]} |
| preprocessing | {preprocessing} |
| source checkpoint | `{source}` |

## How it was trained

{_fine_tuning_section(config.get("fine_tuning"))}

## Use

```python
from lerobot_tfd import TFDEncoder

encoder = TFDEncoder.from_pretrained("<this repo id or directory>")
embeddings = encoder(images)  # (B, {config["embed_dim"]}); uint8 or [0, 1] float images, CHW or HWC
features = encoder.encode_clips(clips)  # per-frame (B, T, D), dense (B, T, P, D), clip (B, D)
```

As the visual encoder of a LeRobot behaviour-cloning policy:

```bash
lerobot-train --policy.type=tfd_bc --policy.encoder=<this repo id or directory> --dataset.repo_id=<dataset>
```

## Citation

```bibtex
{_CITATION}
```
"""
