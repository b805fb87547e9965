"""`lerobot-tfd-fanuc` command line (see `lerobot_tfd.datasets.fanuc`)."""

# No `from __future__ import annotations`: LeRobot's `parser.wrap` reads the config class off the annotation.

import logging

from lerobot.configs import parser

from lerobot_tfd.datasets.fanuc import FanucConfig, convert


@parser.wrap()
def fanuc(cfg: FanucConfig) -> None:
    root, report = convert(cfg)
    print(
        f"{report.episodes} episodes, {report.frames} frames, {len(report.tasks)} tasks written to {root}; "
        f"joint-velocity source: {report.velocity_sources}; skipped: {len(report.skipped)}"
    )


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    fanuc()


if __name__ == "__main__":
    main()
