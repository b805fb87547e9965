"""`lerobot-tfd-fanuc` command line (see `lerobot_tfd.datasets.fanuc`)."""

from __future__ import annotations

from lerobot_tfd.cli import run_cli
from lerobot_tfd.datasets.fanuc import FanucConfig, FanucConversionError, convert


def fanuc(cfg: FanucConfig) -> None:
    root, report = convert(cfg)
    print(
        f"{report.episodes} episodes, {report.frames} frames, {len(report.tasks)} tasks written to {root}; "
        f"joint-velocity source: {report.velocity_sources}; skipped: {len(report.skipped)}"
    )


def main() -> None:
    """`lerobot-tfd-fanuc` entry point."""
    run_cli(FanucConfig, fanuc, prog="lerobot-tfd-fanuc", user_errors=(FanucConversionError, FileExistsError))


if __name__ == "__main__":
    main()
