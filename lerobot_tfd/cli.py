"""The one shape of every `lerobot-tfd-*` command line: logging, LeRobot's `parser.wrap`, clean errors.

    def main() -> None:
        run_cli(SynthConfig, synthesize_and_report, prog="lerobot-tfd-synth")

LeRobot's `parser.wrap` (draccus underneath, with `--config_path`, `--help` scoped to the config class and
plugin discovery) reads the config class off the annotation of the function it wraps; `run_cli` builds that
function for `config_class`, so the CLI modules need neither the annotation trick nor a nested function.
Bad input ends the program with one line, `<prog>: <message>`, and exit status 1 instead of a traceback:
an existing output (`FileExistsError`), a missing input (`FileNotFoundError`, `NotADirectoryError`), any
`lerobot_tfd.errors.UserInputError`, the command's own `user_errors`, and bad settings -- a config
`__post_init__` that refuses a value, which draccus reports as "Couldn't instantiate class ..." with the
reason two tracebacks above: `run_cli` shows the reason.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable
from typing import Any

from draccus.utils import DraccusException, ParsingError
from lerobot.configs import parser

from lerobot_tfd.errors import UserInputError

LOG_FORMAT = "%(levelname)s %(asctime)s %(name)s: %(message)s"

# What every command shows as one line (bad input, fully explained by its message).
USER_ERRORS: tuple[type[BaseException], ...] = (
    UserInputError,
    FileExistsError,
    FileNotFoundError,
    NotADirectoryError,
)


def config_error_reason(error: ParsingError) -> str:
    """The reason behind draccus's "Couldn't instantiate class ..." wrapper: the first exception down its
    chain that is not draccus's own (a `__post_init__`'s ValueError, say); the wrapper's message when there
    is none."""
    reason: BaseException = error
    while isinstance(reason, DraccusException) and (reason.__cause__ or reason.__context__) is not None:
        reason = reason.__cause__ or reason.__context__
    return str(reason) or type(reason).__name__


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
        user_errors: exception types shown as one line (`<prog>: <message>`) with exit status 1, besides
            `USER_ERRORS`.
        argv: the arguments (default `sys.argv[1:]`); for tests.
    """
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
    except ParsingError as exc:
        sys.exit(f"{prog}: invalid settings: {config_error_reason(exc)}")
    except (*USER_ERRORS, *user_errors) as exc:
        sys.exit(f"{prog}: {exc}")
    finally:
        sys.argv = saved
