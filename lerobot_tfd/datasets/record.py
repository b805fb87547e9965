"""`lerobot-tfd-record`: demonstrations as a LeRobotDataset -- MetaWorld experts (`metaworld_record`) or
Franka Kitchen / Adroit states of a Minari dataset re-rendered (`minari_record`)."""

from __future__ import annotations

from lerobot_tfd.cli import run_cli
from lerobot_tfd.datasets.metaworld_record import RecordConfig, record_metaworld
from lerobot_tfd.datasets.minari_record import record_minari


def record(cfg: RecordConfig) -> None:
    root = record_metaworld(cfg) if cfg.suite == "metaworld" else record_minari(cfg)
    print(f"dataset written to {root}")


def main() -> None:
    """`lerobot-tfd-record` entry point."""
    run_cli(
        RecordConfig, record, prog="lerobot-tfd-record", user_errors=(FileExistsError, NotADirectoryError)
    )


if __name__ == "__main__":
    main()
