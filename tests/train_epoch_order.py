"""Run by `tests/test_train.py` under torchrun: the fusion trainer on several CPU processes, recording the
(epoch, index) of every training sample each process makes into `<out>/rank<r>.json`.

    torchrun --standalone --nproc_per_node=2 -m tests.train_epoch_order <fho root> <out>
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from lerobot_tfd import train
from lerobot_tfd.data.fho_dataset import FHODataset
from lerobot_tfd.fusion import FusionConfig


def main(root: str, out: str) -> None:
    seen: list[tuple[int, int]] = []
    real = FHODataset._rng

    def spy(self: FHODataset, index: int):  # noqa: ANN202
        if self.train:
            seen.append((self.epoch, index))
        return real(self, index)

    FHODataset._rng = spy
    decoder = FusionConfig(num_frames=4, d_model=32, num_heads=4, num_layers=1, dim_feedforward=64)
    cfg = train.TrainConfig(
        encoder="r3m-resnet18",
        encoder_weights="random",
        decoder=decoder,
        data=train.DataConfig(root=root, image_size=32, num_workers=0, val_split=None),
        steps=7,  # 10 clips, batch 2, 2 processes: 2 steps an epoch (the 5th batch dropped) -> epochs 0..3
        batch_size=2,
        save_freq=7,
        log_freq=7,
        seed=7,
        output_dir=str(Path(out) / "run"),
    )
    rank = int(os.environ.get("RANK", 0))  # the process group is gone once `run` returns
    train.run(cfg)
    (Path(out) / f"rank{rank}.json").write_text(json.dumps(seen))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
