"""The one kind of error a `lerobot-tfd-*` command shows as a single line: bad input the message explains.

    raise UserInputError(f"{path}: not a lerobot-tfd-embed record (needs `tool`, `encoder` and `cameras`)")

An error of this kind names the file, key or option at fault and what to do about it, so the command line
(`lerobot_tfd.cli.run_cli`) prints `<prog>: <message>` and exits with status 1 instead of a traceback. The
package's own error classes for bad input (a damaged file, a checkpoint of another backbone, embeddings of
another encoder, a backbone without weights, ...) derive from it; it is a `ValueError`, so code that catches
those keeps working.
"""

from __future__ import annotations


class UserInputError(ValueError):
    """Bad input -- a file, a key, an option -- fully explained by the message."""
