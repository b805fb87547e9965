"""`lerobot-tfd-record`: expert demonstrations as a LeRobotDataset (see `metaworld_record`)."""

# No `from __future__ import annotations` here: LeRobot's `parser.wrap` reads the config class off the
# annotation of `record`, which must be the class, not a string.

import logging

from lerobot.configs import parser

from lerobot_tfd.datasets.metaworld_record import RecordConfig, record_metaworld
from lerobot_tfd.datasets.minari_record import record_minari


@parser.wrap()
def record(cfg: RecordConfig) -> None:
    root = record_metaworld(cfg) if cfg.suite == "metaworld" else record_minari(cfg)
    print(f"dataset written to {root}")


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    record()


if __name__ == "__main__":
    main()
