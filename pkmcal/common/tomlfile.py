"""Reading the project's TOML files (machine specs, rig files, study files) with errors that name the file."""

from __future__ import annotations

import tomllib
from pathlib import Path

__all__ = ["read_toml"]


def read_toml(path, error: type[Exception]) -> dict:
    """The parsed TOML of an existing file ``path``, or ``error`` naming the file.

    A file that is not UTF-8 text, or not valid TOML (the message gives line and
    column), raises ``error(message)``; the caller checks that the file exists
    (its "not found" message says what the file should be).
    """
    p = Path(path)
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise error(f"{p}: not a text file ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{p}: not valid TOML: {exc}") from None
