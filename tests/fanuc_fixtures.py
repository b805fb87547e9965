"""Fanuc RLDS inputs for tests and benchmarks.

`REAL_FIXTURE` was written by the real TFDS writer (`tests/fixtures/fanuc/make_fixture.py`): 3 episodes of 7,
9 and 6 steps. `write_builder` writes more episodes in the same layout (the fixture's dataset_info.json and
features.json, TFRecord shards of flattened Examples) with the package's own TFRecord writer, and can damage
them on purpose.
"""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np
from PIL import Image

from lerobot_tfd.datasets.tfrecord import build_example, write_record

REAL_FIXTURE = Path(__file__).parent / "fixtures" / "fanuc" / "berkeley_fanuc_manipulation_0.1.0"
NAME = "berkeley_fanuc_manipulation"


def joint_angles(i: int, n: int) -> np.ndarray:
    """The fixture's joint trajectory of episode i (make_fixture.py): 0.1 (j+1) sin(0.3 t + i + j)."""
    t = np.arange(n, dtype=np.float32)
    return np.stack([0.1 * (j + 1) * np.sin(0.3 * t + i + j) for j in range(6)], axis=1).astype(np.float32)


def _png(rng: np.random.Generator, size: int = 224) -> bytes:
    base = rng.integers(0, 255, size=(8, 8, 3), dtype=np.uint8)
    # blocky: realistic PNG sizes, fast
    img = np.kron(base, np.ones((size // 8, size // 8, 1), dtype=np.uint8))
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def example_values(i: int, n: int, rng: np.random.Generator) -> dict:
    q = joint_angles(i, n)
    grip = (np.arange(n) < n // 2).astype(np.float32)
    state = np.concatenate([q, grip[:, None], np.zeros((n, 6), np.float32)], axis=1)
    instr = [b"Push the box to the left.", b"Close the laptop.", b"Open the drawer."][i % 3]
    return {
        "steps/observation/image": [_png(rng) for _ in range(n)],
        "steps/observation/wrist_image": [_png(rng) for _ in range(n)],
        "steps/observation/state": state,
        "steps/observation/end_effector_state": np.tile(
            np.array([0.5, 0, 0.3, 0, 0, 0, 1], np.float32), (n, 1)
        ),
        "steps/action": np.full((n, 6), 0.01, np.float32),
        "steps/discount": np.ones(n, np.float32),
        "steps/reward": (np.arange(n) == n - 1).astype(np.float32),
        "steps/is_first": (np.arange(n) == 0).astype(np.int64),
        "steps/is_last": (np.arange(n) == n - 1).astype(np.int64),
        "steps/is_terminal": (np.arange(n) == n - 1).astype(np.int64),
        "steps/language_instruction": [instr] * n,
        "steps/language_embedding": np.zeros((n, 512), np.float32),
        "episode_metadata/file_path": [f"/data/generated/episode_{i}.npy".encode()],
    }


def write_builder(
    dst: Path, episodes: int = 4, steps: int = 8, shards: int = 2, seed: int = 0, edit=None
) -> Path:  # noqa: ANN001 - edit(i, values) may change an episode's values
    """A builder directory with `episodes` generated episodes over `shards` TFRecord shards."""
    dst = Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copy(REAL_FIXTURE / "features.json", dst / "features.json")
    info = json.loads((REAL_FIXTURE / "dataset_info.json").read_text())
    per = [len(range(s, episodes, shards)) for s in range(shards)]
    info["splits"][0]["shardLengths"] = [str(n) for n in per]
    (dst / "dataset_info.json").write_text(json.dumps(info, indent=2))
    rng = np.random.default_rng(seed)
    handles = [open(dst / f"{NAME}-train.tfrecord-{s:05d}-of-{shards:05d}", "wb") for s in range(shards)]
    try:
        for i in range(episodes):
            values = example_values(i, steps, rng)
            if edit is not None:
                values = edit(i, values)
            write_record(handles[i % shards], build_example(values))
    finally:
        for h in handles:
            h.close()
    return dst
