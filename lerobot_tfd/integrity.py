"""Saved files that are what they claim to be: content hashes, JSON and safetensors read with errors that name
the file and say what is wrong.

A saved `TFDEncoder` and a saved `tfd_bc` policy record the SHA-256 of their `model.safetensors` in their
`config.json` (`weights_sha256`); loading recomputes it and refuses a file whose content differs -- a damaged
or truncated download, a file overwritten in place -- instead of loading weights that give NaN or nonsense.
Files saved before the hash existed load with the structural checks only (the safetensors header and the
tensor shapes).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch

from lerobot_tfd.errors import UserInputError

HASH_KEY = "weights_sha256"
_CHUNK = 1 << 22


class IntegrityError(UserInputError):
    """A saved file that is damaged, truncated or not of the expected kind; the message names the file."""


def sha256_file(path: str | Path) -> str:
    """The SHA-256 of a file's bytes, as 64 hex digits."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def check_hash(path: str | Path, expected: str | None, recorded_in: str) -> None:
    """Raise `IntegrityError` when `path`'s content hash is not `expected` (None: none recorded, no check)."""
    if expected is None:
        return
    actual = sha256_file(path)
    if actual != expected:
        raise IntegrityError(
            f"{path}: its content (sha256 {actual[:16]}...) is not what {recorded_in} records (sha256 "
            f"{expected[:16]}...): the file is damaged or incomplete -- download or save it again"
        )


def read_json(path: str | Path, what: str = "file") -> dict[str, Any]:
    """A JSON object from `path`, or an `IntegrityError` naming the file (not JSON, not an object)."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise IntegrityError(f"{path}: this {what} is not valid JSON ({e}); restore it or save again") from e
    if not isinstance(data, dict):
        raise IntegrityError(f"{path}: this {what} must hold a JSON object, found a {type(data).__name__}")
    return data


def load_safetensors(path: str | Path, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """`safetensors.torch.load_file`, with a truncated or non-safetensors file named in the error."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(str(path), device=str(device))
    except SafetensorError as e:
        raise IntegrityError(
            f"{path}: not a readable safetensors file ({e}) -- truncated or damaged? "
            "download or save it again"
        ) from e
