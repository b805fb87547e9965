"""`tfd_bc`: behaviour cloning over a frozen visual encoder, R3M's downstream protocol, as a LeRobot policy.

    image_k --TFDEncoder--> e_k (B, D) --concat--> [e_1 .. e_K, proprio] --BatchNorm1d--> MLP --> actions

After Nair et al. 2022 (R3M, `evaluation/r3meval/utils/fc_network.py`), which the TFD paper (Huo et al. 2023)
follows downstream. Departures: actions are normalised (MEAN_STD) by LeRobot's processor, and a chunk of
`chunk_size` actions may be predicted (1 by default, the protocol).

Batch keys (after the preprocessor):
    <camera key>        float (B, 3, H, W) in [0, 1]   -- not normalised: the encoder does that itself
    observation.state   float (B, S)                    -- when proprioception is used
    action              float (B, chunk, A)             -- training; `action_is_pad` (B, chunk) masks ends
    index               int   (B,)                      -- training; keys the embedding cache
"""

from __future__ import annotations

from collections import deque
from typing import Any

import torch
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor, nn

from lerobot_tfd.compat import config_dtype
from lerobot_tfd.policies.card import encoder_card_section, model_card
from lerobot_tfd.policies.embedding_cache import EmbeddingCache
from lerobot_tfd.policies.eval_encoder import EvalEncoder
from lerobot_tfd.policies.eval_inputs import ImageFitter, ViewCheck
from lerobot_tfd.policies.prepare import prepare_config
from lerobot_tfd.policies.saving import HashCheckedSaving
from lerobot_tfd.policies.tfd_bc.configuration_tfd_bc import TFDBCConfig

_ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "gelu": nn.GELU}


class BCHead(nn.Module):
    """R3M's FCNetwork: BatchNorm1d over the input, Linear -> act per hidden layer, a small last layer."""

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


class TFDBCPolicy(HashCheckedSaving, PreTrainedPolicy):
    """Behaviour cloning over a TFDEncoder (see the module docstring)."""

    config_class = TFDBCConfig
    name = "tfd_bc"

    def __init__(self, config: TFDBCConfig, **kwargs: Any) -> None:
        """`kwargs` from LeRobot's factory: `dataset_meta` (the training data's metadata) gives the views the
        policy is trained on and, for a `lerobot-tfd-embed` dataset, its embeddings; `dataset_stats` is not
        needed. `prepare_config` fills in the config's derived fields and validates its features."""
        super().__init__(config)
        self.config = config
        self.encoder = prepare_config(config, kwargs.get("dataset_meta"))
        if config.freeze_encoder:
            self.encoder.requires_grad_(False)
            self.encoder.eval()
        self.action_dim = config.action_feature.shape[0]
        proprio_dim = config.input_features[OBS_STATE].shape[0] if config.proprio_enabled else 0
        self.head = BCHead(
            len(config.camera_keys) * self.encoder.embed_dim + proprio_dim,
            config.chunk_size * self.action_dim,
            list(config.hidden_dims),
            activation=config.activation,
            input_batchnorm=config.input_batchnorm,
            last_layer_scale=config.last_layer_scale,
        )
        self.cache = EmbeddingCache()
        self.eval_encoder = EvalEncoder(
            self.encoder, channels_last=config.eval_channels_last, autocast=config.eval_autocast
        )
        self.view_check = ViewCheck(config)
        self.fit_image = ImageFitter(config)
        self._batch_hits = self._batch_lookups = 0
        self.reset()
        dtype = config_dtype(config)  # e.g. torch.bfloat16: the parameters' storage dtype
        if dtype is not None:
            self.to(dtype)  # the encoder's preprocessing follows its buffers: images reach it in `dtype` too

    def train(self, mode: bool = True) -> TFDBCPolicy:
        """As nn.Module.train, but a frozen encoder stays in eval mode (its BatchNorm statistics are fixed).
        Training uses the standard memory layout (see `eval_channels_last`)."""
        super().train(mode)
        if self.config.freeze_encoder:
            self.encoder.eval()
        if mode:
            self.eval_encoder.set_layout(torch.contiguous_format)
        return self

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
        self.eval_encoder.reset()

    # ------------------------------------------------------------------------------------------ features
    @property
    def cache_active(self) -> bool:
        return self.config.embedding_cache and self.config.freeze_encoder and self.cache.enabled

    def _encode(self, images: Tensor) -> Tensor:
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.config.freeze_encoder):
            return self.eval_encoder(images)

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
            # precomputed by this encoder (lerobot-tfd-embed): no image to encode
            if embedded.get(key) in batch:
                parts.append(batch[embedded[key]].to(self.head.out.weight.dtype))
                continue
            if key not in batch:
                have = sorted(k for k in batch if k.startswith("observation"))
                raise KeyError(
                    f"tfd_bc expects camera `{key}` in the batch; it has {have}. Map an env's camera onto it "
                    f"with --rename_map='{{\"<the env's key>\": \"{key}\"}}' (the package's env types give "
                    "theirs as `observation.image`, the view chosen with --env.camera)"
                )
            parts.append(self._embed_camera(key, self.fit_image(key, batch[key]), index))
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
        self.view_check(batch.get("info"))
        if not self._action_queue:
            with self.eval_encoder.selecting():
                chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]  # (B, n, A)
            # autocast's output back in the parameters' dtype
            self._action_queue.extend(chunk.to(self.head.out.weight.dtype).transpose(0, 1))
        return self._action_queue.popleft()

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """MSE to the demonstrated actions, masked by `action_is_pad`; `reduction="none"`: (B,) losses."""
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
        if pad is None:
            valid = torch.ones(pred.shape[:2], device=pred.device)
        else:
            valid = (~pad.bool()).to(pred.dtype)
        # in float32 whatever the parameters' dtype (mse_loss's backward refuses mixed dtypes)
        sq = F.mse_loss(pred.float(), target.float(), reduction="none") * valid.float().unsqueeze(-1)
        counts = valid.sum(dim=1) * self.action_dim  # (B,)
        per_sample = sq.sum(dim=(1, 2)) / counts.clamp_min(1)
        loss = per_sample if reduction == "none" else sq.sum() / counts.sum().clamp_min(1)
        info = {"mse": (sq.detach().sum() / counts.sum().clamp_min(1)).item()}
        if self.cache_active and self._batch_lookups:
            info["cache_hit_rate"] = self._batch_hits / self._batch_lookups  # of this batch
        return loss, info

    def prepare_saving(self) -> None:
        """Weights are saved in the standard memory layout."""
        self.eval_encoder.set_layout(torch.contiguous_format)

    # ------------------------------------------------------------------------------------------ Hub
    def generate_model_card(self, *args: Any, **kwargs: Any) -> Any:
        """LeRobot's card with a section naming the visual encoder (`policies.card`). LeRobot 0.6 calls this
        when it pushes a policy; LeRobot 0.7 renders the pushed card from the config alone (the encoder then
        shows in its tags), and called here this returns that card plus the section."""
        cfg = self.config
        details = [
            f"- frozen during behaviour cloning: {'yes' if cfg.freeze_encoder else 'no'}",
            f"- cameras: {', '.join(f'`{k}`' for k in cfg.camera_keys)}; proprioception: "
            f"{'yes' if cfg.proprio_enabled else 'no'}",
        ]
        section = encoder_card_section(cfg, self.encoder.embed_dim, details)
        return model_card(self, section, *args, **kwargs)
