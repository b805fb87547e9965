"""One way to name an encoder everywhere (policy config, CLIs): a backbone name, a directory, or a Hub id."""

from __future__ import annotations

import re
from pathlib import Path

from lerobot_tfd.encoders.registry import BACKBONES, get_backbone_spec, get_family
from lerobot_tfd.encoders.tfd_encoder import RANDOM_WEIGHTS, TFDEncoder
from lerobot_tfd.errors import UserInputError

_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


def encoder_directory(path: Path) -> Path | None:
    """The saved-TFDEncoder directory at or inside `path` (a `lerobot-tfd-train` output keeps it in
    `encoder/`)."""
    for candidate in (path, path / "encoder"):
        if (candidate / "config.json").is_file() and (candidate / "model.safetensors").is_file():
            return candidate
    return None


class MissingWeightsError(UserInputError):
    """A backbone name given where trained weights are needed, with none given and none installed: the encoder
    would be a randomly initialised network. The message names the backbone and the option to pass."""


def has_installed_weights(name: str) -> bool:
    """Whether backbone `name` has pretrained weights that install with the package (the ImageNet family's
    wheels); R3M / MVP / EgoVLP weights must be given as a file."""
    spec = get_backbone_spec(name)
    try:
        return get_family(spec.family).default_weights(spec) is not None
    except ImportError:  # the family ships weights, in a wheel that is not installed: `from_backbone` says so
        return True


def check_weights_given(spec: str, weights: str | None, option: str = "encoder_weights") -> None:
    """Refuse (`MissingWeightsError`, naming `--<option>`) a backbone name that would be randomly initialised:
    no `weights` given and none installed with the package. Saved encoders, Hub ids and `weights="random"`
    pass; so does any spec that is not a backbone name."""
    if spec not in BACKBONES or weights is not None or has_installed_weights(spec):
        return
    raise MissingWeightsError(
        f"backbone {spec!r} has no pretrained weights installed and `{option}` names none: the encoder would "
        f"be a randomly initialised network. Pass `--{option}=<its original checkpoint>` (e.g. R3M's "
        f"model.pt), `--{option}={RANDOM_WEIGHTS}` if a random encoder is what you want, or an encoder with "
        "weights: a pretrained backbone (imagenet-efficientnet-lite0), a saved TFDEncoder "
        "directory or a Hub id"
    )


def locate_encoder(spec: str) -> str | Path:
    """Where encoder `spec` comes from, checked without loading anything: the backbone name itself, the
    directory of a saved TFDEncoder (`spec` or its `encoder/`), or a Hub repo id (str). A `UserInputError`
    names a spec that is none of these -- a missing path, a directory without a saved encoder -- so a command
    can refuse it before it does any work."""
    if spec in BACKBONES:
        return spec
    path = Path(spec).expanduser()
    if path.is_dir():
        directory = encoder_directory(path)
        if directory is None:
            raise UserInputError(
                f"`encoder` directory {path} holds no saved TFDEncoder (config.json + model.safetensors, at "
                "its top or in encoder/)"
            )
        return directory
    if _HUB_ID.match(spec) and not path.exists():
        return spec
    raise UserInputError(
        f"`encoder` {spec!r} is neither a backbone name ({', '.join(BACKBONES)}), nor an existing "
        "directory, nor a Hub repo id (namespace/name)"
    )


def load_encoder(
    spec: str,
    weights: str | None = None,
    image_size: int | None = None,
    *,
    require_weights: bool = False,
    weights_option: str = "encoder_weights",
) -> TFDEncoder:
    """A `TFDEncoder` from `spec`:

    * a backbone name (`r3m-resnet18`, ...) -- built, with `weights` imported from an original checkpoint
      (`"random"`: random initialisation, on purpose);
    * a directory holding a saved `TFDEncoder` (config.json + model.safetensors), or a training output
      directory with one in `encoder/`;
    * a Hub repo id (`user/name`) -- read from the Hub, or offline from the local Hub cache.

    `require_weights`: refuse (`MissingWeightsError`) a backbone name that would be randomly initialised
    because no `weights` were given and none install with the package -- what a policy or an embedding pass
    needs, where a random encoder is a silent mistake unless asked for with `weights="random"`.
    `weights_option` is how the error names the option (`--policy.encoder_weights`, ...).
    """
    if spec in BACKBONES:
        if require_weights:
            check_weights_given(spec, weights, weights_option)
        return TFDEncoder.from_backbone(spec, weights=weights, image_size=image_size)
    if weights is not None:
        raise UserInputError(
            f"`encoder_weights` ({weights}) imports an original checkpoint into a backbone; `encoder` must "
            f"then be a backbone name ({', '.join(BACKBONES)}), not {spec!r}"
        )
    encoder = TFDEncoder.from_pretrained(locate_encoder(spec))
    if image_size is not None and image_size != encoder.image_size:
        raise UserInputError(
            f"`encoder` {spec!r} was saved at image_size={encoder.image_size}; it cannot run at {image_size} "
            "(leave the image size unset)"
        )
    return encoder
