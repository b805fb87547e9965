"""The one shape of every `lerobot-tfd-*` command line: logging, LeRobot's `parser.wrap`, clean errors.

    def main() -> None:
        run_cli(SynthConfig, synthesize_and_report, prog="lerobot-tfd-synth")

LeRobot's `parser.wrap` (draccus underneath, with `--config_path`, `--help` scoped to the config class and
plugin discovery) reads the config class off the annotation of the function it wraps; `run_cli` builds that
function for `config_class`, so the CLI modules need neither the annotation trick nor a nested function.
Errors listed in `user_errors` (bad input the message fully explains) end the program with
`<prog>: <message>` and exit status 1 instead of a traceback.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable
from typing import Any

LOG_FORMAT = "%(levelname)s %(asctime)s %(name)s: %(message)s"


def run_cli[C](
    config_class: type[C],
    body: Callable[[C], Any],
    *,
    prog: str,
    user_errors: tuple[type[BaseException], ...] = (),
    argv: list[str] | None = None,
) -> Any:
    """Parse the command line into `config_class` (LeRobot's parser) and call `body(cfg)`.

    Args:
        config_class: the dataclass of the command's options.
        body: what the command does with the parsed config.
        prog: the command's name, prefixed to user-error messages.
        user_errors: exception types shown as one line (`<prog>: <message>`) with exit status 1.
        argv: the arguments (default `sys.argv[1:]`); for tests.
    """
    from lerobot.configs import parser

    # `force`: importing LeRobot (here or through the command's own modules) installs a WARNING-level handler.
    logging.basicConfig(level=logging.INFO, format=LOG_FORMAT, force=True)

    def command(cfg: Any) -> Any:
        return body(cfg)

    command.__annotations__ = {"cfg": config_class, "return": Any}
    command.__name__ = command.__qualname__ = prog.replace("-", "_")
    saved = sys.argv
    if argv is not None:
        sys.argv = [prog, *argv]
    try:
        return parser.wrap()(command)()
    except user_errors as exc:
        sys.exit(f"{prog}: {exc}")
    finally:
        sys.argv = saved
