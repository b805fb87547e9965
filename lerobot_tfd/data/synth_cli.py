"""`lerobot-tfd-synth` command line (see `lerobot_tfd.data.sim_fho`)."""

# No `from __future__ import annotations`: LeRobot's `parser.wrap` reads the config class off the annotation.

from lerobot.configs import parser

from lerobot_tfd.data.sim_fho import SynthConfig, synthesize


@parser.wrap()
def synth(cfg: SynthConfig) -> None:
    root = synthesize(cfg)
    print(f"simulated FHO data written to {root}")
