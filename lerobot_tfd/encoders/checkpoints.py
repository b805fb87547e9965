"""Import of original checkpoint files (R3M's, MVP's, EgoVLP's, ...) into the package's backbones.

The files are read with `torch.load(..., weights_only=True)`: they are pickles, and nothing in them is
executed. How each family's files hold its weights is the family's `checkpoint_layout` and hooks (described
in its module, e.g. `lerobot_tfd.encoders.resnet`; see shared/reference/paper_backbones_data.md, sections
2-5); this module is the machinery they share: read the file, tell which family it is of, unwrap the state
dict, strip DataParallel's `module.` and the wrapper prefix, drop the keys of heads, language models and
decoders, let the family adapt position embeddings (resampled `pos_embed`, a `temporal_embed` fitted to the
frame count), check shapes and load. Missing or unexpected keys are an error unless `strict=False`; a shape
mismatch always is.
"""

from __future__ import annotations

import logging
import pickle
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import safetensors.torch
import torch
from torch import Tensor, nn

from lerobot_tfd.encoders.base import Backbone, BackboneSpec, CheckpointError
from lerobot_tfd.encoders.registry import FAMILIES, get_family

__all__ = [
    "CheckpointError",
    "ImportReport",
    "describe_checkpoint",
    "extract_backbone_state_dict",
    "load_original_checkpoint",
    "read_checkpoint_file",
]

logger = logging.getLogger(__name__)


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


# Keys of heads, language models and decoders that any file may carry next to the backbone (the TFD decoder:
# `remove_language_head` in the authors' r3mplus); each family's layout adds its own (`foreign`).
_FOREIGN = (
    "text_model.",
    "txt_proj.",
    "vid_proj",
    "decoder",
    "first_decoder_layer",
    "resnet_proj",
    "encoder_layer",
    "head.",
    "fc.",
    "pre_logits.",
    "fc_norm.",
)


def read_checkpoint_file(path: str | Path) -> Mapping:
    """Read a checkpoint without executing it: `.safetensors` directly, anything else as a weights-only
    pickle."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint file {path} does not exist")
    if path.is_dir():
        raise CheckpointError(
            f"{path} is a directory; an original checkpoint is one file (for a saved TFDEncoder directory "
            "use TFDEncoder.from_pretrained)"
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
            f"{path}: refused to unpickle it with weights_only=True -- it is either not a PyTorch checkpoint "
            f"or it holds Python objects besides tensors ({str(e).splitlines()[0]}). If you trust the file, "
            "load it yourself and re-save only its state dict with torch.save(state_dict, path)."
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


def describe_checkpoint(obj: Mapping, families: tuple[type[Backbone], ...] = FAMILIES) -> str | None:
    """Best guess of the family whose layout a loaded checkpoint has ('r3m', 'mvp', 'egovlp', ...) or None.

    The order of `families` does not matter: a family's own top-level container decides; otherwise the
    family with the most specific evidence (`Backbone.checkpoint_evidence`) wins, and a tie is no answer.
    """
    owners = [f for f in families if (own := f.checkpoint_layout.own_container) is not None and own in obj]
    if len(owners) == 1:
        return owners[0].family
    for key in dict.fromkeys(k for f in families for k in f.checkpoint_layout.containers):
        if isinstance(obj.get(key), Mapping):
            obj = obj[key]
            break
    keys = [k for k in obj if isinstance(k, str)]
    evidence = {f.family: f.checkpoint_evidence(keys) for f in families}
    best = max(evidence.values(), default=0)
    winners = [name for name, score in evidence.items() if score == best]
    return winners[0] if best > 0 and len(winners) == 1 else None


def extract_backbone_state_dict(
    obj: Mapping, family: str, path: str | Path
) -> tuple[dict[str, Tensor], list[str], str]:
    """Unwrap, strip prefixes and drop non-backbone keys; keys come back as the family's original module
    names them (without the package module's `checkpoint_layout.target_prefix`).

    Returns (state dict, dropped keys, a description of the layout found).
    """
    family_cls = get_family(family)
    layout_of = family_cls.checkpoint_layout
    layout = "flat state dict"
    for key in layout_of.containers:
        if isinstance(obj.get(key), Mapping):
            obj, layout = obj[key], f"['{key}']"
            break
    tensors = _flat_tensors(obj)
    if not tensors:
        raise CheckpointError(
            f"{path}: no tensors found (top-level keys: {sorted(map(str, obj))[:10]}); expected the "
            f"{family} layout described in {family_cls.__module__}"
        )
    # A file that wraps its backbone (`convnet.`, `video_model.`) keeps everything else outside it.
    wrapper = next(
        (w for w in layout_of.wrappers if any(k.removeprefix("module.").startswith(w) for k in tensors)), None
    )
    foreign = _FOREIGN + layout_of.foreign
    stripped: dict[str, Tensor] = {}
    dropped: list[str] = []
    for key, value in tensors.items():
        name = key.removeprefix("module.")
        if wrapper is not None:
            if not name.startswith(wrapper):
                dropped.append(key)
                continue
            name = name[len(wrapper) :]
        if name.startswith(foreign):
            dropped.append(key)
            continue
        stripped[name] = value
    data_parallel = any(k.startswith("module.") for k in tensors)
    layout += f" with {'module.' if data_parallel else ''}{wrapper or ''}* keys"
    return stripped, dropped, layout


def load_original_checkpoint(
    backbone: nn.Module,
    spec: BackboneSpec,
    path: str | Path,
    strict: bool = True,
    temporal_fix: str = "zeros",
) -> ImportReport:
    """Load an original checkpoint file of `spec.family` into `backbone` (the family's module built for
    `spec`).

    Raises `CheckpointError` naming the file when it is unreadable, of another family, of another size, or
    (with `strict=True`) leaves keys missing or unexpected.
    """
    family = spec.family
    family_cls = get_family(family)
    obj = read_checkpoint_file(path)
    found = describe_checkpoint(obj)
    if found is not None and found != family:
        raise CheckpointError(
            f"{path}: not a {family} checkpoint for backbone {spec.name!r}; it looks like "
            f"{get_family(found).kind} checkpoint (use a {found}-* backbone)"
        )
    sd, dropped, layout = extract_backbone_state_dict(obj, family, path)
    prefix = family_cls.checkpoint_layout.target_prefix
    target = backbone.state_dict()
    adapted = family_cls.adapt_checkpoint(sd, target, temporal_fix=temporal_fix)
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
        hint = family_cls.checkpoint_size_hint(sd, spec)
        shown = ", ".join(f"{k}: file {a} vs model {b}" for k, a, b in mismatched[:5])
        raise CheckpointError(
            f"{path}: {len(mismatched)} tensors have other shapes than backbone {spec.name!r} expects{hint} "
            f"({shown}{', ...' if len(mismatched) > 5 else ''})"
        )

    result = backbone.load_state_dict(sd, strict=False)
    missing, unexpected = list(result.missing_keys), list(result.unexpected_keys)
    if strict and (missing or unexpected):
        hint = family_cls.checkpoint_size_hint(sd, spec)
        raise CheckpointError(
            f"{path}: keys do not match backbone {spec.name!r} -- {len(missing)} missing "
            f"{missing[:8]}{' ...' if len(missing) > 8 else ''}, {len(unexpected)} unexpected "
            f"{unexpected[:8]}{' ...' if len(unexpected) > 8 else ''}{hint}. Pass strict=False to load "
            "anyway."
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
