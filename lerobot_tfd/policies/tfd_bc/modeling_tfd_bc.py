"""`tfd_bc`: behaviour cloning over a frozen visual encoder, R3M's downstream protocol, as a LeRobot policy.

    image(s) --TFDEncoder--> (B, D) per camera --concat--> [e_1 .. e_K, proprio] --BatchNorm1d--> MLP --> actions

After Nair et al. 2022 (R3M, `evaluation/r3meval/utils/fc_network.py`), which the TFD paper (Huo et al. 2023)
follows downstream. Departures: actions are normalised (MEAN_STD) by LeRobot's processor, and a chunk of
`chunk_size` actions may be predicted (1 by default, the protocol).

Batch keys (after the preprocessor):
    <camera key>        float (B, 3, H, W) in [0, 1]   -- not normalised: the encoder does that itself
    observation.state   float (B, S)                    -- when proprioception is used
    action              float (B, chunk, A)             -- training; `action_is_pad` (B, chunk) masks episode ends
    index               int   (B,)                      -- training; keys the embedding cache
"""

from __future__ import annotations

import contextlib
import contextvars
import copy
import logging
from collections import deque
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor, nn
from torchvision.transforms import v2

from lerobot_tfd.compat import LEROBOT_07
from lerobot_tfd.datasets.embed import (
    EMBEDDINGS_PREFIX,
    EmbeddingsMismatchError,
    identity_differences,
    read_embeddings_record,
)
from lerobot_tfd.encoders import TFDEncoder, load_encoder
from lerobot_tfd.envs import views
from lerobot_tfd.integrity import IntegrityError, check_hash, read_json, sha256_file
from lerobot_tfd.policies.tfd_bc.configuration_tfd_bc import TFDBCConfig

logger = logging.getLogger(__name__)

# Set while `from_pretrained` builds the policy: the encoder is then built from `config.resolved_encoder`
# with random weights that `model.safetensors` overwrites -- never from the network or the original file.
_LOADING_SAVED_POLICY = contextvars.ContextVar("tfd_bc_loading_saved_policy", default=False)

_ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "gelu": nn.GELU}


class BCHead(nn.Module):
    """R3M's FCNetwork: BatchNorm1d over the input, Linear -> act per hidden layer, then a small last layer."""

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden_dims: list[int],
        activation: str = "tanh",
        input_batchnorm: bool = True,
        last_layer_scale: float = 0.01,
    ) -> None:
        super().__init__()
        self.norm = nn.BatchNorm1d(in_dim) if input_batchnorm else nn.Identity()
        layers: list[nn.Module] = []
        width = in_dim
        for hidden in hidden_dims:
            layers += [nn.Linear(width, int(hidden)), _ACTIVATIONS[activation]()]
            width = int(hidden)
        self.mlp = nn.Sequential(*layers)
        self.out = nn.Linear(width, out_dim)
        with torch.no_grad():  # R3M: `param.data = 1e-2 * param.data` for the last layer's weight and bias
            self.out.weight.mul_(last_layer_scale)
            self.out.bias.mul_(last_layer_scale)

    def forward(self, x: Tensor) -> Tensor:
        return self.out(self.mlp(self.norm(x)))


class EmbeddingCache:
    """Outputs of a frozen encoder by (camera, dataset frame `index`), with a pixel fingerprint per entry.

    With a frozen encoder and unchanged pixels an embedding never changes, so a training step on a cached
    frame is an MLP step. Each entry keeps a fingerprint of the pixels it was computed from (a fixed random
    projection of a strided sample of them); a revisit whose pixels differ -- image augmentation, or a
    different dataset behind the same indices -- invalidates the cache and switches it off for good.
    """

    SAMPLES = 4096

    def __init__(self) -> None:
        self.enabled = True
        self.hits = 0
        self.misses = 0
        self.invalidations = 0
        self._emb: dict[str, Tensor] = {}
        self._fp: dict[str, Tensor] = {}
        self._valid: dict[str, Tensor] = {}
        self._weights: dict[tuple[int, str], Tensor] = {}

    def __len__(self) -> int:
        return int(sum(v.sum() for v in self._valid.values()))

    def clear(self) -> None:
        self._emb.clear()
        self._fp.clear()
        self._valid.clear()

    def fingerprint(self, images: Tensor) -> Tensor:
        """(B, ...) pixels -> (B,) float64 fingerprint."""
        flat = images.detach().flatten(1)
        stride = max(1, flat.shape[1] // self.SAMPLES)
        sample = flat[:, ::stride].double()
        key = (sample.shape[1], str(sample.device))
        if key not in self._weights:
            gen = torch.Generator().manual_seed(sample.shape[1])
            self._weights[key] = torch.rand(sample.shape[1], generator=gen, dtype=torch.float64).to(
                sample.device
            )
        return sample @ self._weights[key]

    def lookup(self, camera: str, index: Tensor, fp: Tensor) -> tuple[Tensor, Tensor | None]:
        """(hit mask (B,), embeddings of the hits (n_hits, D) or None). A changed fingerprint invalidates."""
        valid = self._valid.get(camera)
        if valid is None:
            self.misses += index.numel()
            return torch.zeros_like(index, dtype=torch.bool), None
        inside = index < valid.shape[0]
        safe = torch.where(inside, index, torch.zeros_like(index))
        known = inside & valid[safe]
        if known.any():
            stale = known & ~torch.isclose(self._fp[camera][safe], fp, rtol=1e-6, atol=1e-6)
            if stale.any():
                self.invalidations += int(stale.sum())
                self.enabled = False
                self.clear()
                logger.warning(
                    "tfd_bc embedding cache: the pixels of frame index %d (camera %s) changed since it was cached "
                    "(image augmentation?); the cache is cleared and switched off for this run",
                    int(index[stale][0]),
                    camera,
                )
                self.misses += index.numel()
                return torch.zeros_like(index, dtype=torch.bool), None
        self.hits += int(known.sum())
        self.misses += int((~known).sum())
        return known, self._emb[camera][safe[known]]

    def store(self, camera: str, index: Tensor, fp: Tensor, emb: Tensor) -> None:
        if not self.enabled or index.numel() == 0:
            return
        needed = int(index.max()) + 1
        if camera not in self._valid:
            self._emb[camera] = emb.new_zeros(0, emb.shape[1])
            self._fp[camera] = fp.new_zeros(0)
            self._valid[camera] = torch.zeros(0, dtype=torch.bool, device=emb.device)
        if needed > self._valid[camera].shape[0]:
            size = max(needed, 2 * self._valid[camera].shape[0], 1024)
            grow = size - self._valid[camera].shape[0]
            self._emb[camera] = torch.cat([self._emb[camera], emb.new_zeros(grow, emb.shape[1])])
            self._fp[camera] = torch.cat([self._fp[camera], fp.new_zeros(grow)])
            self._valid[camera] = torch.cat([self._valid[camera], self._valid[camera].new_zeros(grow)])
        self._emb[camera][index] = emb.detach()
        self._fp[camera][index] = fp
        self._valid[camera][index] = True


def adopt_embeddings(config: TFDBCConfig, record: dict, root: Any) -> None:
    """Train from a `lerobot-tfd-embed` dataset: each camera's embedding key goes into `embedding_keys`, and out of
    the input features (LeRobot must neither normalise them nor look for them in an env); the cameras go (back)
    in, as the images the policy encodes at evaluation. A camera the policy uses without an embedding, or an
    encoder that is not frozen, is refused."""
    cameras = record["cameras"]
    if not cameras:
        raise EmbeddingsMismatchError(f"dataset {root}: its meta/tfd_embeddings.json names no camera")
    features = {k: v for k, v in (config.input_features or {}).items() if not k.startswith(EMBEDDINGS_PREFIX)}
    for camera, entry in cameras.items():
        features.setdefault(camera, PolicyFeature(type=FeatureType.VISUAL, shape=tuple(entry["shape"])))
    config.input_features = features
    missing = [k for k in config.camera_keys if k not in cameras]
    if missing:
        raise EmbeddingsMismatchError(
            f"dataset {root} has embeddings of cameras {sorted(cameras)} but not of {missing}, which the policy "
            "uses; embed them all with lerobot-tfd-embed, or pick cameras with --policy.image_keys"
        )
    if not config.freeze_encoder:
        raise EmbeddingsMismatchError(
            f"dataset {root} holds precomputed embeddings, which stand for a frozen encoder; "
            "--policy.freeze_encoder=false fine-tunes the encoder: train it on the images instead"
        )
    config.embedding_keys = {k: cameras[k]["embedding_key"] for k in config.camera_keys}


def check_embedding_identity(record: dict, ours: dict, root: Any) -> None:
    """Refuse embeddings that another encoder, image size, preprocessing or set of weights made."""
    theirs = {k: v for k, v in record["encoder"].items() if k != "encoder"}
    differ = identity_differences(theirs, ours)
    if differ:
        raise EmbeddingsMismatchError(
            f"dataset {root}: its embeddings were made by encoder {record['encoder'].get('encoder')!r} "
            f"({theirs.get('backbone')} at {theirs.get('image_size')} px), not by this policy's encoder "
            f"({ours.get('backbone')} at {ours.get('image_size')} px); they differ in "
            + "; ".join(differ)
            + ". Embed the dataset with the policy's encoder (lerobot-tfd-embed --encoder=...), or train on the "
            "images"
        )


_ENCODER_ARGS = ("backbone", "image_size")


def _saved_encoder_args(config: TFDBCConfig) -> dict:
    """The arguments that rebuild a saved policy's encoder exactly (`config.resolved_encoder`); a clear refusal
    when config.json lost them -- never an encoder rebuilt at another size."""
    saved = config.resolved_encoder or {}
    missing = [k for k in _ENCODER_ARGS if saved.get(k) is None]
    if missing:
        field = "`resolved_encoder`" if not saved else f"`resolved_encoder.{missing[0]}`"
        raise ValueError(
            f"config.json of this tfd_bc policy has no {field}: its encoder cannot be rebuilt exactly (the weights "
            "in model.safetensors fit one architecture and image size). Repair it by writing the encoder's "
            '`"resolved_encoder": {"backbone": ..., "image_size": ..., "num_frames": ...}` into config.json -- the '
            "values are in the config.json of the encoder the policy was trained on (or of the lerobot-train run's "
            "checkpoint) -- or train and save the policy again"
        )
    if config.encoder_image_size is not None and config.encoder_image_size != saved["image_size"]:
        raise ValueError(
            f"config.json of this tfd_bc policy is inconsistent: `encoder_image_size` is "
            f"{config.encoder_image_size} but `resolved_encoder.image_size` is {saved['image_size']}"
        )
    return saved


# The modules whose ops autocast runs in its lower precision with every floating argument cast (their weights
# included): `TFDBCPolicy._autocast_encoder` stores those weights cast once.
_AUTOCAST_LOWP_MODULES = (nn.Conv1d, nn.Conv2d, nn.Conv3d, nn.ConvTranspose1d, nn.ConvTranspose2d,
                          nn.ConvTranspose3d, nn.Linear)  # fmt: skip


class TFDBCPolicy(PreTrainedPolicy):
    """Behaviour cloning over a TFDEncoder (see the module docstring)."""

    config_class = TFDBCConfig
    name = "tfd_bc"

    def __init__(self, config: TFDBCConfig, **kwargs: Any) -> None:
        """`kwargs` from LeRobot's factory: `dataset_meta` (the training data's metadata) gives the views the
        policy is trained on (`train_suite`, `train_views`); `dataset_stats` is not needed."""
        super().__init__(config)
        dataset_meta = kwargs.get("dataset_meta")
        root = getattr(dataset_meta, "root", None)
        embeddings = read_embeddings_record(root) if root is not None else None
        if embeddings is not None:
            adopt_embeddings(config, embeddings, root)
        config.validate_features()
        self.config = config
        if root is not None:
            suite, cams = views.dataset_views(root)
            config.train_suite, config.train_views = suite, (cams or None)
            config.train_task = views.dataset_task(root)
        self.encoder = self._build_encoder(config)
        if embeddings is not None:
            check_embedding_identity(embeddings, self.encoder.identity(), root)
        config.tags = sorted(set(config.tags or []) | set(encoder_tags(config)))
        if config.freeze_encoder:
            self.encoder.requires_grad_(False)
            self.encoder.eval()
        action_dim = config.action_feature.shape[0]
        proprio_dim = config.input_features[OBS_STATE].shape[0] if config.proprio_enabled else 0
        in_dim = len(config.camera_keys) * self.encoder.embed_dim + proprio_dim
        self.head = BCHead(
            in_dim,
            config.chunk_size * action_dim,
            list(config.hidden_dims),
            activation=config.activation,
            input_batchnorm=config.input_batchnorm,
            last_layer_scale=config.last_layer_scale,
        )
        self.action_dim = action_dim
        self.cache = EmbeddingCache()
        self._warned_sizes: set[str] = set()
        self._checked_views: set[tuple] = set()
        self._batch_hits = self._batch_lookups = 0
        self._autocasting = False  # inside select_action's `eval_autocast` context
        self.reset()
        dtype = getattr(
            config, "dtype", None
        )  # LeRobot 0.7: the parameters' storage dtype, e.g. torch.bfloat16
        if dtype is not None:
            self.to(dtype)  # the encoder's preprocessing follows its buffers: images reach it in `dtype` too

    # ------------------------------------------------------------------------------------------ building
    @staticmethod
    def _build_encoder(config: TFDBCConfig) -> TFDEncoder:
        if _LOADING_SAVED_POLICY.get():
            return TFDEncoder(**_saved_encoder_args(config))
        encoder = load_encoder(
            config.encoder, weights=config.encoder_weights, image_size=config.encoder_image_size
        )
        config.resolved_encoder = encoder.constructor_args()
        config.encoder_image_size = encoder.image_size
        return encoder

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: Any, **kwargs: Any) -> TFDBCPolicy:
        """LeRobot's loading; the encoder comes from `model.safetensors` with everything else. A local
        `config.json` that is not JSON is named before LeRobot parses it."""
        local_config = Path(str(pretrained_name_or_path)) / "config.json"
        if kwargs.get("config") is None and local_config.is_file():
            read_json(local_config, "tfd_bc policy config")
        token = _LOADING_SAVED_POLICY.set(True)
        try:
            return super().from_pretrained(pretrained_name_or_path, **kwargs)
        finally:
            _LOADING_SAVED_POLICY.reset(token)

    @classmethod
    def _load_as_safetensor(cls, model: Any, model_file: str, map_location: str, strict: bool) -> Any:
        """LeRobot's weight loading, after checking the file's content hash against `config.weights_sha256`
        (policies saved before the hash existed get the structural checks only)."""
        from safetensors import SafetensorError

        check_hash(model_file, model.config.weights_sha256, "the policy's config.json (`weights_sha256`)")
        try:
            return super()._load_as_safetensor(model, model_file, map_location, strict)
        except SafetensorError as e:
            raise IntegrityError(
                f"{model_file}: not a readable safetensors file ({e}) -- truncated or damaged? download or "
                "save the policy again"
            ) from e

    def _save_pretrained(self, save_directory: Path, *args: Any, **kwargs: Any) -> None:
        """LeRobot's saving (of contiguous weights, as safetensors stores them), then the content hash of
        `model.safetensors` into `config.json`."""
        self._encoder_layout(torch.contiguous_format)
        super()._save_pretrained(save_directory, *args, **kwargs)
        self.config.weights_sha256 = sha256_file(Path(save_directory) / "model.safetensors")
        self.config._save_pretrained(save_directory)

    def train(self, mode: bool = True) -> TFDBCPolicy:
        """As nn.Module.train, but a frozen encoder stays in eval mode (its BatchNorm statistics are fixed).
        Training uses the standard memory layout (see `eval_channels_last`)."""
        super().train(mode)
        if self.config.freeze_encoder:
            self.encoder.eval()
        if mode:
            self._encoder_layout(torch.contiguous_format)
        return self

    def _encoder_layout(self, layout: torch.memory_format) -> None:
        if getattr(self, "_layout", torch.contiguous_format) != layout:
            # outside inference mode (LeRobot's rollout selects actions in it): the converted weights stay
            # ordinary tensors, with version counters, usable for training again
            with torch.inference_mode(False):
                self.encoder.to(memory_format=layout)
            self._layout = layout

    def get_optim_params(self) -> list:
        head = [p for p in self.head.parameters() if p.requires_grad]
        if self.config.freeze_encoder:
            return head
        lr = self.config.encoder_lr if self.config.encoder_lr is not None else self.config.optimizer_lr
        return [
            {"params": head},
            {"params": [p for p in self.encoder.parameters() if p.requires_grad], "lr": lr},
        ]

    def reset(self) -> None:
        """A new episode: an empty action queue, and the `eval_autocast` copy of the encoder made afresh."""
        self._action_queue: deque[Tensor] = deque([], maxlen=self.config.n_action_steps)
        self.__dict__["_lowp_encoder"] = None  # not a submodule, so never in the state dict

    # ------------------------------------------------------------------------------------------ features
    @property
    def cache_active(self) -> bool:
        return self.config.embedding_cache and self.config.freeze_encoder and self.cache.enabled

    def _fit_image(self, key: str, images: Tensor) -> Tensor:
        """Images of another size than the training data's are resized (and centre-cropped to the training
        aspect ratio) to the training size, so the encoder sees them as it saw the training frames."""
        _, height, width = self.config.input_features[key].shape
        if tuple(images.shape[-2:]) == (height, width):
            return images
        h_in, w_in = images.shape[-2:]
        if key not in self._warned_sizes:
            self._warned_sizes.add(key)
            aspect = " and aspect ratio" if h_in * width != w_in * height else ""
            logger.warning(
                "tfd_bc: camera `%s` gives %dx%d images but the policy was trained on %dx%d ones; they are resized "
                "(size%s differ) -- expect a drop if the views differ",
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

    def _encode(self, images: Tensor) -> Tensor:
        if getattr(self, "_layout", torch.contiguous_format) == torch.channels_last and images.ndim == 4:
            images = images.contiguous(memory_format=torch.channels_last)
        encoder = self._autocast_encoder() if self._autocasting else self.encoder
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.config.freeze_encoder):
            return encoder(images)

    def _autocast_encoder(self) -> nn.Module:
        """The encoder `select_action` runs under `eval_autocast`: a copy whose convolution and linear weights
        are stored in the autocast dtype already. Autocast casts those weights on every call (at batch 1 on a
        CPU, about a third of the encoder's time: 11.4 -> 8.2 ms for a ResNet-18 at 224 px here); the cast
        is deterministic, so the copy gives autocast's numbers exactly. Made afresh at every `reset()` (each
        episode), and within an episode again whenever the encoder's memory layout, its tensors or their
        contents change (a tensor's version counter moves on every in-place write, `load_state_dict`
        included; a write through `.data` moves none and is seen at the next `reset()`)."""
        tensors = [*self.encoder.parameters(), *self.encoder.buffers()]
        if any(t.is_inference() for t in tensors):  # weights made under inference mode have no version
            return self.encoder  # counter to tell a change by: plain autocast, casting on every call
        layout, versions = getattr(self, "_layout", None), [t._version for t in tensors]
        cached = self.__dict__["_lowp_encoder"]
        if (
            cached is not None
            and cached["layout"] == layout
            and cached["versions"] == versions
            and len(cached["tensors"]) == len(tensors)
            and all(a is b for a, b in zip(cached["tensors"], tensors, strict=True))
        ):
            return cached["module"]
        dtype = getattr(torch, self.config.eval_autocast)
        with torch.inference_mode(False):
            lowp = copy.deepcopy(self.encoder)
            for module in lowp.modules():
                if isinstance(module, _AUTOCAST_LOWP_MODULES):
                    for name, param in module.named_parameters(recurse=False):
                        if param.is_floating_point():
                            setattr(module, name, nn.Parameter(param.detach().to(dtype), requires_grad=False))
        # the tensors themselves are held, not their ids: a freed tensor's id can come back on a new one
        self.__dict__["_lowp_encoder"] = {
            "layout": layout,
            "versions": versions,
            "tensors": tensors,
            "module": lowp,
        }
        return lowp

    def _embed_camera(self, key: str, images: Tensor, index: Tensor | None) -> Tensor:
        if index is None or not self.cache_active:
            return self._encode(images)
        index = index.reshape(-1).long()
        fp = self.cache.fingerprint(images)
        hit, cached = self.cache.lookup(key, index, fp)
        self._batch_hits += int(hit.sum())
        self._batch_lookups += hit.numel()
        if cached is not None and bool(hit.all()):
            return cached
        miss = ~hit
        fresh = self._encode(images[miss])  # (n_miss, D)
        self.cache.store(key, index[miss], fp[miss], fresh)
        out = fresh.new_empty(images.shape[0], fresh.shape[1])
        out[miss] = fresh
        if cached is not None:
            out[hit] = cached
        return out

    def features(self, batch: dict[str, Tensor]) -> Tensor:
        """[embedding of each camera, proprio] -> (B, K*D [+ S])."""
        index = batch.get("index")  # dataset batches only: keys the embedding cache
        self._batch_hits = self._batch_lookups = 0
        parts = []
        embedded = self.config.embedding_keys or {}
        for key in self.config.camera_keys:
            if (
                embedded.get(key) in batch
            ):  # precomputed by this encoder (lerobot-tfd-embed): no image to encode
                parts.append(batch[embedded[key]].to(self.head.out.weight.dtype))
                continue
            if key not in batch:
                have = sorted(k for k in batch if k.startswith("observation"))
                raise KeyError(
                    f"tfd_bc expects camera `{key}` in the batch; it has {have}. Map an env's camera onto it with "
                    f"--rename_map='{{\"<the env's key>\": \"{key}\"}}' (the package's env types give theirs as "
                    "`observation.image`, the view chosen with --env.camera)"
                )
            parts.append(self._embed_camera(key, self._fit_image(key, batch[key]), index))
        if self.config.proprio_enabled:
            if OBS_STATE not in batch:
                raise KeyError(f"tfd_bc was trained with proprioception but the batch has no `{OBS_STATE}`")
            parts.append(batch[OBS_STATE].to(parts[0].dtype))
        return torch.cat(parts, dim=-1)

    # ------------------------------------------------------------------------------------------ policy API
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """(B, chunk_size, action_dim) normalised actions."""
        out = self.head(self.features(batch))  # (B, chunk * A)
        return out.unflatten(-1, (self.config.chunk_size, self.action_dim))

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs: Any) -> Tensor:
        """(B, action_dim): the next action, from a queue refilled with `n_action_steps` of a predicted chunk.
        The encoder runs as `eval_channels_last` and `eval_autocast` say."""
        self.eval()
        self._check_view(batch.get("info"))
        if not self._action_queue:
            if self.config.eval_channels_last:
                self._encoder_layout(torch.channels_last)
            self._autocasting = self.config.eval_autocast is not None
            try:
                with self._eval_autocast():
                    chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]  # (B, n, A)
            finally:
                self._autocasting = False
            # autocast's output back in the parameters' dtype
            self._action_queue.extend(chunk.to(self.head.out.weight.dtype).transpose(0, 1))
        return self._action_queue.popleft()

    def _eval_autocast(self) -> Any:
        if self.config.eval_autocast is None:
            return contextlib.nullcontext()
        device = next(self.head.parameters()).device.type
        return torch.autocast(device, dtype=getattr(torch, self.config.eval_autocast))

    def _check_view(self, info: Any) -> None:
        """Warn loudly once per evaluated view that is not the one trained on, or raise on every call
        (`view_mismatch=error`); see `lerobot_tfd.envs.views`."""
        tag = info.get(views.INFO_KEY) if isinstance(info, dict) else None
        if not tag or self.config.view_mismatch == "ignore":
            return
        seen = tuple(sorted(tag.items()))
        if seen in self._checked_views:
            return
        message = views.view_mismatch(self.config.train_suite, self.config.train_views, tag)
        if message is not None and self.config.view_mismatch == "error":
            raise ValueError(f"{message} (--policy.view_mismatch=warn only warns)")
        self._checked_views.add(seen)
        if message is None:
            return
        bar = "!" * 100
        tail = "Set --policy.view_mismatch=error to stop here, or ignore to silence this."
        logger.warning("\n%s\n%s %s\n%s", bar, message, tail, bar)

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """MSE to the demonstrated actions, masked by `action_is_pad`; `reduction="none"` gives (B,) losses."""
        if reduction not in ("mean", "none"):
            raise ValueError(f"`reduction` must be 'mean' or 'none', got {reduction!r}")
        pred = self.predict_action_chunk(batch)  # (B, chunk, A)
        target = batch[ACTION]
        if target.ndim == 2:
            target = target.unsqueeze(1)  # (B, 1, A)
        if target.shape != pred.shape:
            raise ValueError(
                f"`action` has shape {tuple(target.shape)}, the policy predicts {tuple(pred.shape)}"
            )
        pad = batch.get(f"{ACTION}_is_pad")
        valid = (
            torch.ones(pred.shape[:2], device=pred.device) if pad is None else (~pad.bool()).to(pred.dtype)
        )
        # in float32 whatever the parameters' dtype (mse_loss's backward refuses mixed dtypes)
        sq = F.mse_loss(pred.float(), target.float(), reduction="none") * valid.float().unsqueeze(-1)
        counts = valid.sum(dim=1) * self.action_dim  # (B,)
        per_sample = sq.sum(dim=(1, 2)) / counts.clamp_min(1)
        loss = per_sample if reduction == "none" else sq.sum() / counts.sum().clamp_min(1)
        info = {"mse": (sq.detach().sum() / counts.sum().clamp_min(1)).item()}
        if self.cache_active and self._batch_lookups:
            info["cache_hit_rate"] = self._batch_hits / self._batch_lookups  # of this batch
        return loss, info

    # ------------------------------------------------------------------------------------------ Hub
    def generate_model_card(self, *args: Any, **kwargs: Any) -> Any:
        """LeRobot's card with a section naming the visual encoder.

        LeRobot 0.6 calls this when it pushes a policy (arguments `dataset_repo_id, model_type, license, tags,
        cfg, dataset_meta`). LeRobot 0.7 renders the pushed card from the config alone, with its own template
        (the encoder then shows in the card's tags, `encoder_tags`); called here, it returns that card plus
        the section."""
        if LEROBOT_07:
            from lerobot.common.train_utils import generate_model_card

            cfg = args[4] if len(args) > 4 else kwargs.get("cfg")
            dataset_meta = args[5] if len(args) > 5 else kwargs.get("dataset_meta")
            card = generate_model_card(self.config, cfg=cfg, dataset_meta=dataset_meta)
        else:
            card = super().generate_model_card(*args, **kwargs)
        card.text = card.text.rstrip() + "\n" + self.encoder_card_section() + "\n"
        return card

    def encoder_card_section(self) -> str:
        """The model card's "Visual encoder" section (Markdown)."""
        enc = self.config.resolved_encoder or {}
        fine = enc.get("fine_tuning") or {}
        lines = [
            "",
            "## Visual encoder",
            "",
            f"- encoder: `{self.config.encoder}` (backbone `{enc.get('backbone')}`, image size {enc.get('image_size')},"
            f" embedding width {self.encoder.embed_dim} per camera)",
            f"- source checkpoint: `{enc.get('source_checkpoint') or 'none'}`",
            f"- fine-tuned with the Task Fusion Decoder: {'yes' if fine else 'no'}"
            + (
                f" ({', '.join(f'{k}: {v}' for k, v in fine.items() if not isinstance(v, dict))})"
                if fine
                else ""
            ),
            f"- frozen during behaviour cloning: {'yes' if self.config.freeze_encoder else 'no'}",
            f"- cameras: {', '.join(f'`{k}`' for k in self.config.camera_keys)}; proprioception: "
            f"{'yes' if self.config.proprio_enabled else 'no'}",
            "",
            "Trained with [lerobot_tfd](https://github.com/lerobot-tfd/lerobot_tfd) (`--policy.type=tfd_bc`); "
            "install it (`pip install lerobot_policy_tfd`) to load this policy with `--policy.path`.",
        ]
        return "\n".join(lines)


def encoder_tags(config: TFDBCConfig) -> list[str]:
    """Hub tags naming a policy's encoder (LeRobot puts `config.tags` in the model card's metadata)."""
    enc = config.resolved_encoder or {}
    tags = ["lerobot_tfd", f"tfd-encoder-{enc.get('backbone')}"]
    if enc.get("fine_tuning"):
        tags.append(f"tfd-fine-tuned-{enc['fine_tuning'].get('tasks', 'all')}")
    return tags
