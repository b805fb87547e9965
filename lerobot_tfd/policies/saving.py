"""Saving and loading a TFD policy: LeRobot's, with the weights' content hash and an offline encoder rebuild.

    class TFDBCPolicy(HashCheckedSaving, PreTrainedPolicy): ...

* saving writes the content hash of `model.safetensors` into `config.json` (`weights_sha256`), of weights in
  the standard memory layout (as safetensors stores them);
* loading refuses a `config.json` that is not JSON, and a `model.safetensors` whose content differs from the
  hash or that is not a readable safetensors file (truncated, damaged), naming the file; policies saved before
  the hash existed get the structural checks only;
* loading builds the policy inside `policy_encoder.loading_saved_policy()`: its encoder is rebuilt from
  `config.resolved_encoder` and gets its weights from `model.safetensors` with everything else.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from safetensors import SafetensorError, safe_open

from lerobot_tfd.integrity import IntegrityError, check_hash, read_json, sha256_file
from lerobot_tfd.policies.policy_encoder import loading_saved_policy


class HashCheckedSaving:
    """LeRobot's `from_pretrained` / `save_pretrained` hooks for a `PreTrainedPolicy` that holds an
    `eval_encoder` (see the module docstring); listed before `PreTrainedPolicy` among the bases."""

    name: str
    config: Any
    # state-dict prefixes every key of which a checkpoint must hold: LeRobot loads with strict=False, which
    # would leave a missing backbone tensor at its random initialisation with only a log line
    required_prefixes: tuple[str, ...] = ()

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: Any, **kwargs: Any) -> Any:
        """LeRobot's loading; the encoder comes from `model.safetensors` with everything else. A local
        `config.json` that is not JSON is named before LeRobot parses it."""
        local_config = Path(str(pretrained_name_or_path)) / "config.json"
        if kwargs.get("config") is None and local_config.is_file():
            read_json(local_config, f"{cls.name} policy config")
        with loading_saved_policy():
            return super().from_pretrained(pretrained_name_or_path, **kwargs)

    @classmethod
    def _load_as_safetensor(cls, model: Any, model_file: str, map_location: str, strict: bool) -> Any:
        """LeRobot's weight loading, after checking the file's content hash against
        `config.weights_sha256`."""
        check_hash(model_file, model.config.weights_sha256, "the policy's config.json (`weights_sha256`)")
        try:
            if cls.required_prefixes:
                _check_required_keys(model, model_file, cls.required_prefixes)
            return super()._load_as_safetensor(model, model_file, map_location, strict)
        except SafetensorError as e:
            raise IntegrityError(
                f"{model_file}: not a readable safetensors file ({e}) -- truncated or damaged? download or "
                "save the policy again"
            ) from e

    def prepare_saving(self) -> None:
        """Called before the weights are written (`tfd_bc`: the standard memory layout)."""

    def _save_pretrained(self, save_directory: Path, *args: Any, **kwargs: Any) -> None:
        """LeRobot's saving (of contiguous weights), then the content hash of `model.safetensors` into
        `config.json`."""
        self.prepare_saving()
        super()._save_pretrained(save_directory, *args, **kwargs)
        self.config.weights_sha256 = sha256_file(Path(save_directory) / "model.safetensors")
        self.config._save_pretrained(save_directory)


def _check_required_keys(model: Any, model_file: str, prefixes: tuple[str, ...]) -> None:
    """Refuse a checkpoint that lacks a tensor of `model` under one of `prefixes`, naming them."""
    with safe_open(model_file, framework="pt") as f:
        have = set(f.keys())
    want = [k for k in model.state_dict() if k.startswith(prefixes)]
    missing = [k for k in want if k not in have]
    if missing:
        raise IntegrityError(
            f"{model_file}: {len(missing)} of the {len(want)} backbone tensors are missing (e.g. "
            f"{', '.join(missing[:3])}): the {model.name} policy cannot be rebuilt from it -- save it again"
        )
