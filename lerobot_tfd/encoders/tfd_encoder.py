"""`TFDEncoder`: a visual encoder with its own preprocessing, saved and shared as a Hub model.

    from lerobot_tfd import TFDEncoder
    enc = TFDEncoder.from_backbone("r3m-resnet50", weights="~/.r3m/r3m_50/model.pt")   # original checkpoint
    emb = enc(images)                     # (B, D): uint8 or [0, 1] float, CHW or HWC, any size
    feats = enc.encode_clips(clips)       # ClipFeatures: (B, T, D) per frame, (B, T, P, D) dense, (B, D) clip
    enc.save_pretrained("my_encoder")     # config.json + model.safetensors + README.md (model card)
    enc = TFDEncoder.from_pretrained("my_encoder" or "user/repo")

The weights in `model.safetensors` are the whole encoder: loading never re-reads the original checkpoint
and never touches the network for a local directory.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import torch
from huggingface_hub import ModelCard, ModelCardData, PyTorchModelHubMixin, constants, hf_hub_download
from huggingface_hub.errors import (
    EntryNotFoundError,
    HFValidationError,
    LocalEntryNotFoundError,
    RepositoryNotFoundError,
)
from safetensors.torch import load_file, save_model
from torch import Tensor, nn

from lerobot_tfd.encoders.base import Backbone, ClipFeatures
from lerobot_tfd.encoders.card import render_encoder_card
from lerobot_tfd.encoders.checkpoints import ImportReport, load_original_checkpoint
from lerobot_tfd.encoders.preprocess import ImagePreprocessor
from lerobot_tfd.encoders.registry import BackboneSpec, get_backbone_spec
from lerobot_tfd.encoders.resnet import R3MResNet
from lerobot_tfd.encoders.timesformer import SpaceTimeTransformer
from lerobot_tfd.encoders.vit import MVPViT

logger = logging.getLogger(__name__)

CONFIG_FORMAT = 1


def build_backbone(spec: BackboneSpec, image_size: int, num_frames: int) -> Backbone:
    """A randomly initialised backbone module for `spec` at `image_size` (no weights are downloaded)."""
    if spec.family == "r3m":
        return R3MResNet(**spec.arch)
    if spec.family == "mvp":
        return MVPViT(**spec.arch, img_size=image_size)
    return SpaceTimeTransformer(**spec.arch, img_size=image_size, num_frames=num_frames)


class TFDEncoder(
    nn.Module,
    PyTorchModelHubMixin,
    library_name="lerobot_tfd",
    tags=["lerobot", "robotics", "visual-representation", "task-fusion-decoder"],
    repo_url="https://github.com/lerobot-tfd/lerobot_tfd",
    paper_url="https://arxiv.org/abs/2310.03023",
):
    """A backbone (R3M ResNet, MVP ViT or EgoVLP TimeSformer) with the preprocessing it was trained with.

    Args:
        backbone: a backbone name (`lerobot_tfd.encoders.available_backbones()`).
        image_size: square input side; defaults to the backbone's own (224; 256 for `mvp-vitl16`).
            Smaller sizes (e.g. 112) trade accuracy for speed on a CPU.
        num_frames: the most frames a clip may have (TimeSformer's `temporal_embed`; ignored otherwise).
        source_checkpoint: provenance -- the original checkpoint the weights were imported from.
        fine_tuning: provenance -- how the weights were fine-tuned (filled in by `lerobot-tfd-train`).

    The constructor builds a randomly initialised backbone; use `from_backbone` to import an original
    checkpoint and `from_pretrained` to load a saved encoder.
    """

    def __init__(
        self,
        backbone: str,
        image_size: int | None = None,
        num_frames: int = 16,
        source_checkpoint: str | None = None,
        fine_tuning: dict | None = None,
    ) -> None:
        super().__init__()
        self.spec = get_backbone_spec(backbone)
        self.backbone_name = backbone
        self.image_size = int(image_size or self.spec.input_size)
        if self.image_size < 32:
            raise ValueError(f"`image_size` must be at least 32, got {self.image_size}")
        if self.spec.family != "r3m" and self.image_size % 16:
            raise ValueError(
                f"`image_size` must be a multiple of the patch size 16 for {backbone!r}, got {self.image_size}"
            )
        self.num_frames = int(num_frames)
        self.source_checkpoint = source_checkpoint
        self.fine_tuning = dict(fine_tuning) if fine_tuning else None
        resize, crop = self.spec.preprocessing_for(self.image_size)
        self.preprocess = ImagePreprocessor(self.image_size, resize, crop, self.spec.mean, self.spec.std)
        self.backbone = build_backbone(self.spec, self.image_size, self.num_frames)
        self.import_report: ImportReport | None = None

    # ---------------------------------------------------------------------------------------------- building
    @classmethod
    def from_backbone(
        cls,
        name: str,
        weights: str | Path | None = None,
        *,
        image_size: int | None = None,
        num_frames: int = 16,
        strict: bool = True,
        temporal_fix: str = "zeros",
    ) -> TFDEncoder:
        """An encoder for backbone `name`, with weights imported from an original checkpoint file.

        Args:
            name: backbone name, e.g. `r3m-resnet18`, `mvp-vits16`, `egovlp-timesformer`.
            weights: path of an original R3M / MVP / EgoVLP checkpoint (layouts in
                `lerobot_tfd.encoders.checkpoints`), or None for random initialisation.
            strict: refuse a checkpoint that leaves backbone keys missing or has unexpected ones.
            temporal_fix: EgoVLP only -- how a `temporal_embed` shorter than `num_frames` is extended
                (`zeros`, EgoVLP's default, or `interp`).
        """
        source = str(Path(weights).expanduser()) if weights is not None else None
        encoder = cls(name, image_size=image_size, num_frames=num_frames, source_checkpoint=source)
        if source is not None:
            encoder.import_report = load_original_checkpoint(
                encoder.backbone, encoder.spec, source, strict=strict, temporal_fix=temporal_fix
            )
        return encoder

    # ---------------------------------------------------------------------------------------------- facts
    @property
    def embed_dim(self) -> int:
        """D, the width of `encoder(images)` and of every feature in `encode_clips`."""
        return self.backbone.embed_dim

    @property
    def is_video(self) -> bool:
        return self.backbone.is_video

    @property
    def grid_size(self) -> tuple[int, int]:
        """(h, w) of the dense features at this encoder's image size (7x7 for a ResNet or 14x14 for a ViT at 224)."""
        return self.backbone.grid_size(self.image_size)

    @property
    def num_patches(self) -> int:
        h, w = self.grid_size
        return h * w

    @property
    def device(self) -> torch.device:
        return self.preprocess.scale.device

    # ---------------------------------------------------------------------------------------------- forward
    def forward(self, images: Tensor) -> Tensor:
        """Images (N, 3, H, W) or (N, H, W, 3), uint8 or float in [0, 1], any size -> embeddings (N, D)."""
        return self.backbone.forward_frames(self.preprocess(images))[0]

    def forward_features(self, images: Tensor) -> tuple[Tensor, Tensor]:
        """Images as in `forward` -> global (N, D) and dense (N, P, D) features."""
        return self.backbone.forward_frames(self.preprocess(images))

    def encode_clips(self, clips: Tensor, mode: str = "joint") -> ClipFeatures:
        """Clips (B, T, 3, H, W) or (B, T, H, W, 3), uint8 or float in [0, 1] -> `ClipFeatures`.

        `mode` matters for the TimeSformer only: `joint` attends across the T frames in one pass, `frames`
        encodes each frame alone (see `SpaceTimeTransformer.forward_clip`). Image backbones always encode
        frames one by one.
        """
        clips = ImagePreprocessor.to_channels_first(clips, name="clips", rank=5)
        b, t = clips.shape[:2]
        if self.is_video and t > self.num_frames:
            raise ValueError(
                f"`clips` have {t} frames; this encoder takes at most num_frames={self.num_frames}"
            )
        x = self.preprocess(clips.flatten(0, 1)).unflatten(0, (b, t))  # (B, T, 3, S, S)
        if isinstance(self.backbone, SpaceTimeTransformer):
            return self.backbone.forward_clip(x, mode=mode)
        if mode not in ("joint", "frames"):
            raise ValueError(f"`mode` must be 'joint' or 'frames', got {mode!r}")
        return self.backbone.forward_clip(x)

    # ---------------------------------------------------------------------------------------------- saving
    def constructor_args(self) -> dict[str, Any]:
        """The arguments that rebuild this encoder's architecture (and provenance) with `TFDEncoder(**args)`."""
        return {
            "backbone": self.backbone_name,
            "image_size": self.image_size,
            "num_frames": self.num_frames,
            "source_checkpoint": self.source_checkpoint,
            "fine_tuning": self.fine_tuning,
        }

    def config_dict(self) -> dict[str, Any]:
        """What `config.json` holds: the constructor arguments plus facts for people reading the file."""
        return {
            **self.constructor_args(),
            "embed_dim": self.embed_dim,
            "family": self.spec.family,
            "preprocessing": {
                "input": "uint8 [0, 255] or float [0, 1], CHW or HWC",
                "resize_shorter_side": self.preprocess.resize_size,
                "center_crop": self.preprocess.crop_size,
                "image_size": self.image_size,
                "mean": list(self.spec.mean),
                "std": list(self.spec.std),
            },
            "format": CONFIG_FORMAT,
        }

    def _save_pretrained(self, save_directory: Path) -> None:
        """Weights, config.json and the model card (written here, so the mixin keeps ours)."""
        save_model(self, str(save_directory / constants.SAFETENSORS_SINGLE_FILE))
        (save_directory / constants.CONFIG_NAME).write_text(json.dumps(self.config_dict(), indent=2) + "\n")
        (save_directory / "README.md").write_text(str(self.generate_model_card()))

    def generate_model_card(self, *args: Any, **kwargs: Any) -> ModelCard:
        tags = sorted(
            {*(self._hub_mixin_info.model_card_data.tags or []), self.spec.family, self.backbone_name}
        )
        card_data = ModelCardData(
            library_name="lerobot_tfd", tags=tags, pipeline_tag="image-feature-extraction"
        )
        return ModelCard(render_encoder_card(card_data.to_yaml(), self.config_dict()))

    @classmethod
    def from_pretrained(cls, pretrained_model_name_or_path: str | Path, **kwargs: Any) -> TFDEncoder:
        """A saved encoder from a local directory or a Hub repo id (offline: from the local Hub cache).

        Keyword arguments as huggingface_hub's `from_pretrained` (`revision`, `cache_dir`, `token`,
        `local_files_only`, ...) plus `map_location` and `strict` (default True).
        """
        name = str(pretrained_model_name_or_path)
        try:
            return super().from_pretrained(name, **kwargs)
        except (LocalEntryNotFoundError, EntryNotFoundError, RepositoryNotFoundError) as e:
            raise FileNotFoundError(
                f"TFDEncoder {name!r}: no such local directory, and its files are neither on the Hub nor in the "
                f"local Hub cache ({type(e).__name__}: {str(e).splitlines()[0]})"
            ) from e
        except HFValidationError as e:
            raise FileNotFoundError(
                f"TFDEncoder {name!r} is neither an existing directory nor a valid Hub repo id ({e})"
            ) from e

    @classmethod
    def _from_pretrained(
        cls,
        *,
        model_id: str,
        revision: str | None,
        cache_dir: str | Path | None,
        force_download: bool,
        local_files_only: bool,
        token: str | bool | None,
        map_location: str = "cpu",
        strict: bool = True,
        **model_kwargs: Any,
    ) -> TFDEncoder:
        """Load config.json + model.safetensors from a directory or a Hub repo, strictly by default."""
        if os.path.isdir(model_id):
            weights = Path(model_id) / constants.SAFETENSORS_SINGLE_FILE
            if not (Path(model_id) / constants.CONFIG_NAME).is_file():
                raise FileNotFoundError(
                    f"{model_id} is not a saved TFDEncoder: it has no {constants.CONFIG_NAME}"
                )
            if not weights.is_file():
                raise FileNotFoundError(f"{model_id} is not a saved TFDEncoder: it has no {weights.name}")
        else:
            try:
                weights = Path(
                    hf_hub_download(
                        repo_id=model_id,
                        filename=constants.SAFETENSORS_SINGLE_FILE,
                        revision=revision,
                        cache_dir=cache_dir,
                        force_download=force_download,
                        token=token,
                        local_files_only=local_files_only,
                    )
                )
            except (LocalEntryNotFoundError, EntryNotFoundError, RepositoryNotFoundError) as e:
                raise FileNotFoundError(
                    f"could not get {constants.SAFETENSORS_SINGLE_FILE} of TFDEncoder {model_id!r} (a local "
                    f"directory of that name does not exist, and the Hub / local Hub cache has no such file: {e})"
                ) from e
        if "backbone" not in model_kwargs:
            raise ValueError(f"{model_id}: config.json names no `backbone`; is this a TFDEncoder?")
        model = cls(**model_kwargs)
        state = load_file(str(weights), device=map_location)
        result = model.load_state_dict(state, strict=False)
        if strict and (result.missing_keys or result.unexpected_keys):
            raise ValueError(
                f"{weights}: weights do not match a {model.backbone_name} encoder -- missing "
                f"{result.missing_keys[:8]}, unexpected {result.unexpected_keys[:8]}"
            )
        model.to(map_location)
        model.eval()
        return model

    def extra_repr(self) -> str:
        return f"backbone={self.backbone_name!r}, image_size={self.image_size}, embed_dim={self.embed_dim}"
