"""One way to name an encoder everywhere (policy config, CLIs): a backbone name, a directory, or a Hub id."""

from __future__ import annotations

import re
from pathlib import Path

from lerobot_tfd.encoders.registry import BACKBONES
from lerobot_tfd.encoders.tfd_encoder import TFDEncoder

_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


def encoder_directory(path: Path) -> Path | None:
    """The saved-TFDEncoder directory at or inside `path` (a `lerobot-tfd-train` output keeps it in `encoder/`)."""
    for candidate in (path, path / "encoder"):
        if (candidate / "config.json").is_file() and (candidate / "model.safetensors").is_file():
            return candidate
    return None


def load_encoder(spec: str, weights: str | None = None, image_size: int | None = None) -> TFDEncoder:
    """A `TFDEncoder` from `spec`:

    * a backbone name (`r3m-resnet18`, ...) -- built, with `weights` imported from an original checkpoint;
    * a directory holding a saved `TFDEncoder` (config.json + model.safetensors), or a training output
      directory with one in `encoder/`;
    * a Hub repo id (`user/name`) -- read from the Hub, or offline from the local Hub cache.
    """
    if spec in BACKBONES:
        return TFDEncoder.from_backbone(spec, weights=weights, image_size=image_size)
    if weights is not None:
        raise ValueError(
            f"`encoder_weights` ({weights}) imports an original checkpoint into a backbone; `encoder` must then "
            f"be a backbone name ({', '.join(BACKBONES)}), not {spec!r}"
        )
    path = Path(spec).expanduser()
    if path.is_dir():
        directory = encoder_directory(path)
        if directory is None:
            raise ValueError(
                f"`encoder` directory {path} holds no saved TFDEncoder (config.json + model.safetensors, at its top "
                "or in encoder/)"
            )
        encoder = TFDEncoder.from_pretrained(directory)
    elif _HUB_ID.match(spec) and not path.exists():
        encoder = TFDEncoder.from_pretrained(spec)
    else:
        raise ValueError(
            f"`encoder` {spec!r} is neither a backbone name ({', '.join(BACKBONES)}), nor an existing directory, "
            "nor a Hub repo id (namespace/name)"
        )
    if image_size is not None and image_size != encoder.image_size:
        raise ValueError(
            f"`encoder` {spec!r} was saved at image_size={encoder.image_size}; it cannot run at {image_size} "
            "(leave the image size unset)"
        )
    return encoder
