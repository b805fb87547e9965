"""Import of the original R3M, MVP and EgoVLP checkpoints into the package's backbones.

The files are read with `torch.load(..., weights_only=True)`: they are pickles, and nothing in them is
executed. Layouts accepted (see shared/reference/paper_backbones_data.md, sections 2-5):

* **R3M** (`~/.r3m/r3m_{18,34,50}/model.pt`): `torch.load(f)["r3m"]`, a DataParallel state dict with
  `module.convnet.*` keys plus a language head (`module.lang_enc.*`, `module.lang_rew.*`) that is dropped.
  Also accepted: the TFD authors' fine-tuned ResNet (`r3m88.pth`: flat, `module.video_model.*`, decoder keys
  dropped) and a plain torchvision ResNet state dict (ImageNet weights; `fc.*` dropped).
* **MVP** (`mvp.load(name)` files): `["model"]` (or a flat dict) with timm ViT keys; MAE decoder keys
  (`decoder_*`, `mask_token`) and classifier heads are dropped.
* **EgoVLP** (`egovlp.pth`): `["state_dict"]` with `module.video_model.*` keys (text model and projections
  dropped); the TFD authors' `egovlp84.pth` (flat) too. `temporal_embed` is sliced or padded to the model's
  frame count, as EgoVLP's `_inflate_positional_embeds` does.

`pos_embed` is resampled (timm's `resample_abs_pos_embed`) when the model runs at another image size than
the checkpoint. Missing or unexpected keys are an error unless `strict=False`; a shape mismatch always is.
"""

from __future__ import annotations

import logging
import pickle
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import safetensors.torch
import torch
from timm.layers import resample_abs_pos_embed
from torch import Tensor, nn

from lerobot_tfd.encoders.registry import BackboneSpec

logger = logging.getLogger(__name__)


class CheckpointError(ValueError):
    """A checkpoint file that cannot be imported, with the file and the reason in the message."""


@dataclass
class ImportReport:
    """What an import did: where the weights came from and which keys were set aside."""

    path: str
    layout: str
    loaded: int
    dropped: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    adapted: list[str] = field(default_factory=list)


# Per family: where the state dict sits in the file, which key prefixes wrap the backbone, which keys belong
# to something other than the backbone, and the prefix the package's backbone module uses.
_CONTAINERS = {"r3m": ("r3m", "state_dict"), "mvp": ("model", "state_dict"), "egovlp": ("state_dict",)}
_WRAPPERS = {"r3m": ("convnet.", "video_model."), "mvp": ("video_model.",), "egovlp": ("video_model.",)}
_TARGET_PREFIX = {"r3m": "convnet.", "mvp": "vit.", "egovlp": ""}
_R3M_NAMES = ("r3m-resnet18", "r3m-resnet34", "r3m-resnet50")
_KIND = {"r3m": "an R3M / torchvision ResNet", "mvp": "an MVP ViT", "egovlp": "an EgoVLP TimeSformer"}
# Keys of heads, language models and the TFD decoder (`remove_language_head` in the authors' r3mplus).
_FOREIGN = (
    "lang_enc.",
    "lang_rew.",
    "text_model.",
    "txt_proj.",
    "vid_proj",
    "decoder",
    "first_decoder_layer",
    "resnet_proj",
    "encoder_layer",
    "mask_token",
    "head.",
    "fc.",
    "pre_logits.",
    "fc_norm.",
)


def read_checkpoint_file(path: str | Path) -> Mapping:
    """Read a checkpoint without executing it: `.safetensors` directly, anything else as a weights-only pickle."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint file {path} does not exist")
    if path.is_dir():
        raise CheckpointError(
            f"{path} is a directory; an original checkpoint is one file (for a saved TFDEncoder directory use "
            "TFDEncoder.from_pretrained)"
        )
    if path.suffix == ".safetensors":
        try:
            return safetensors.torch.load_file(str(path))
        except Exception as e:  # safetensors raises its own SafetensorError for bad headers
            raise CheckpointError(f"{path}: not a readable safetensors file ({e})") from e
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        raise CheckpointError(
            f"{path}: refused to unpickle it with weights_only=True -- it is either not a PyTorch checkpoint or it "
            f"holds Python objects besides tensors ({str(e).splitlines()[0]}). If you trust the file, load it "
            "yourself and re-save only its state dict with torch.save(state_dict, path)."
        ) from e
    except Exception as e:  # truncated zips, legacy pickles cut short, text files: each fails differently
        raise CheckpointError(
            f"{path}: not a readable PyTorch checkpoint -- truncated, corrupt or another kind of file? "
            f"({type(e).__name__}: {e})"
        ) from e
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"{path}: expected a dict of tensors, found a {type(obj).__name__}")
    return obj


def _flat_tensors(obj: Mapping) -> dict[str, Tensor]:
    return {k: v for k, v in obj.items() if isinstance(k, str) and isinstance(v, Tensor)}


def describe_checkpoint(obj: Mapping) -> str | None:
    """Best guess of the layout of a loaded checkpoint: 'r3m', 'mvp', 'egovlp' or None."""
    if "r3m" in obj:
        return "r3m"
    for key in ("state_dict", "model"):
        if isinstance(obj.get(key), Mapping):
            obj = obj[key]
            break
    keys = [k for k in obj if isinstance(k, str)]
    if any("timeattn." in k or k.endswith("temporal_embed") for k in keys):
        return "egovlp"
    if any(k.endswith("blocks.0.attn.qkv.weight") for k in keys):
        return "mvp"
    if any(k.endswith("layer1.0.conv1.weight") for k in keys):
        return "r3m"
    return None


def _resnet_depth(keys: list[str]) -> int | None:
    """The torchvision ResNet depth a set of `layerX.Y...` keys belongs to."""
    blocks = {k.split(".")[1] for k in keys if k.startswith("layer3.")}
    bottleneck = any(".conv3." in k for k in keys)
    return {(2, False): 18, (6, False): 34, (6, True): 50, (23, True): 101, (36, True): 152}.get(
        (len(blocks), bottleneck)
    )


def _size_hint(family: str, sd: Mapping[str, Tensor], spec: BackboneSpec) -> str:
    """'; the file holds a ResNet-50: use backbone ...' when the checkpoint is of another size of the family."""
    if family == "r3m":
        depth = _resnet_depth([k.removeprefix("convnet.") for k in sd])
        if depth and f"resnet{depth}" != spec.name.removeprefix("r3m-"):
            name = f"r3m-resnet{depth}"
            use = f": use backbone {name!r}" if name in _R3M_NAMES else " (no such R3M backbone)"
            return f"; the file holds a ResNet-{depth}{use}"
        return ""
    pos = sd.get("vit.pos_embed", sd.get("pos_embed"))
    if pos is not None and pos.shape[-1] != spec.embed_dim:
        name = (
            {384: "mvp-vits16", 768: "mvp-vitb16", 1024: "mvp-vitl16"}.get(pos.shape[-1])
            if family == "mvp"
            else None
        )
        use = f": use backbone {name!r}" if name else ""
        return f"; the file's embedding width is {pos.shape[-1]}, the backbone's {spec.embed_dim}{use}"
    return ""


def extract_backbone_state_dict(
    obj: Mapping, family: str, path: str | Path
) -> tuple[dict[str, Tensor], list[str], str]:
    """Unwrap, strip prefixes and drop non-backbone keys; keys come back as the backbone module names them.

    Returns (state dict, dropped keys, a description of the layout found).
    """
    layout = "flat state dict"
    for key in _CONTAINERS[family]:
        if isinstance(obj.get(key), Mapping):
            obj, layout = obj[key], f"['{key}']"
            break
    tensors = _flat_tensors(obj)
    if not tensors:
        raise CheckpointError(
            f"{path}: no tensors found (top-level keys: {sorted(map(str, obj))[:10]}); expected the "
            f"{family} layout described in lerobot_tfd.encoders.checkpoints"
        )
    # A file that wraps its backbone (`convnet.`, `video_model.`) keeps everything else outside it.
    wrapper = next(
        (w for w in _WRAPPERS[family] if any(k.removeprefix("module.").startswith(w) for k in tensors)), None
    )
    stripped: dict[str, Tensor] = {}
    dropped: list[str] = []
    for key, value in tensors.items():
        name = key.removeprefix("module.")
        if wrapper is not None:
            if not name.startswith(wrapper):
                dropped.append(key)
                continue
            name = name[len(wrapper) :]
        if name.startswith(_FOREIGN):
            dropped.append(key)
            continue
        stripped[name] = value
    data_parallel = any(k.startswith("module.") for k in tensors)
    layout += f" with {'module.' if data_parallel else ''}{wrapper or ''}* keys"
    return stripped, dropped, layout


def _adapt_positional(
    sd: dict[str, Tensor], target: Mapping[str, Tensor], family: str, temporal_fix: str
) -> list[str]:
    """Resample `pos_embed` to the model's grid and fit `temporal_embed` to its frame count, in place."""
    adapted = []
    pos_key = "vit.pos_embed" if family == "mvp" else "pos_embed"
    src_key = pos_key.removeprefix("vit.")
    if family in ("mvp", "egovlp") and src_key in sd and pos_key in target:
        have, want = sd[src_key], target[pos_key]
        if have.ndim == 3 and have.shape[1] != want.shape[1] and have.shape[2] == want.shape[2]:
            side = int(round((want.shape[1] - 1) ** 0.5))
            sd[src_key] = resample_abs_pos_embed(have.float(), new_size=[side, side], num_prefix_tokens=1)
            adapted.append(f"pos_embed resampled from {have.shape[1] - 1} to {want.shape[1] - 1} patches")
    if family == "egovlp" and "temporal_embed" in sd and "temporal_embed" in target:
        have, want_frames = sd["temporal_embed"], target["temporal_embed"].shape[1]
        frames = have.shape[1]
        if frames > want_frames:
            sd["temporal_embed"] = have[:, :want_frames]
            adapted.append(f"temporal_embed sliced from {frames} to {want_frames} frames")
        elif frames < want_frames:
            if temporal_fix == "zeros":
                new = have.new_zeros(have.shape[0], want_frames, have.shape[2])
                new[:, :frames] = have
            elif temporal_fix == "interp":
                new = torch.nn.functional.interpolate(
                    have.float()[None], size=(want_frames, have.shape[2]), mode="bilinear", align_corners=True
                )[0]
            else:
                raise ValueError(f"`temporal_fix` must be 'zeros' or 'interp', got {temporal_fix!r}")
            sd["temporal_embed"] = new
            adapted.append(f"temporal_embed {temporal_fix}-inflated from {frames} to {want_frames} frames")
    return adapted


def load_original_checkpoint(
    backbone: nn.Module,
    spec: BackboneSpec,
    path: str | Path,
    strict: bool = True,
    temporal_fix: str = "zeros",
) -> ImportReport:
    """Load an original checkpoint file of `spec.family` into `backbone` (an `R3MResNet`, `MVPViT` or
    `SpaceTimeTransformer` built for `spec`).

    Raises `CheckpointError` naming the file when it is unreadable, of another family, of another size, or
    (with `strict=True`) leaves keys missing or unexpected.
    """
    family = spec.family
    obj = read_checkpoint_file(path)
    found = describe_checkpoint(obj)
    if found is not None and found != family:
        raise CheckpointError(
            f"{path}: not a {family} checkpoint for backbone {spec.name!r}; it looks like {_KIND[found]} "
            f"checkpoint (use a {found}-* backbone)"
        )
    sd, dropped, layout = extract_backbone_state_dict(obj, family, path)
    prefix = _TARGET_PREFIX[family]
    target = backbone.state_dict()
    adapted = _adapt_positional(sd, target, family, temporal_fix)
    sd = {prefix + k: v for k, v in sd.items()}

    matched = [k for k in sd if k in target]
    if not matched:
        raise CheckpointError(
            f"{path}: not a {family} checkpoint for backbone {spec.name!r}: none of its keys belong to the "
            f"backbone (its keys start {sorted(sd)[:3]}, the backbone expects {sorted(target)[:3]})"
        )

    mismatched = [
        (k, tuple(sd[k].shape), tuple(target[k].shape)) for k in matched if sd[k].shape != target[k].shape
    ]
    if mismatched:
        hint = _size_hint(family, sd, spec)
        shown = ", ".join(f"{k}: file {a} vs model {b}" for k, a, b in mismatched[:5])
        raise CheckpointError(
            f"{path}: {len(mismatched)} tensors have other shapes than backbone {spec.name!r} expects{hint} "
            f"({shown}{', ...' if len(mismatched) > 5 else ''})"
        )

    result = backbone.load_state_dict(sd, strict=False)
    missing, unexpected = list(result.missing_keys), list(result.unexpected_keys)
    if strict and (missing or unexpected):
        hint = _size_hint(family, sd, spec)
        raise CheckpointError(
            f"{path}: keys do not match backbone {spec.name!r} -- {len(missing)} missing "
            f"{missing[:8]}{' ...' if len(missing) > 8 else ''}, {len(unexpected)} unexpected "
            f"{unexpected[:8]}{' ...' if len(unexpected) > 8 else ''}{hint}. Pass strict=False to load anyway."
        )
    if missing or unexpected:
        logger.warning(
            "Non-strict import of %s into %s: %d missing keys %s, %d unexpected keys %s",
            path,
            spec.name,
            len(missing),
            missing[:8],
            len(unexpected),
            unexpected[:8],
        )
    report = ImportReport(
        path=str(path),
        layout=layout,
        loaded=len(matched),
        dropped=dropped,
        missing=missing,
        unexpected=unexpected,
        adapted=adapted,
    )
    logger.info(
        "Imported %d tensors from %s (%s); dropped %d non-backbone keys",
        report.loaded,
        path,
        layout,
        len(dropped),
    )
    return report
