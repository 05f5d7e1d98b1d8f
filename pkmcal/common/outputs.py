"""Results folders: each command marks the folder it writes, and refuses one that another command made.

``pkmcal demo --out DIR`` and ``pkmcal compare --out DIR`` both write a ``summary.md``, a
``results.csv`` or figures into their folder; pointed at the same folder, the second would replace
the first one's files. So a command that writes a results folder calls :func:`claim_output_folder`
before it writes anything. The folder then holds a small marker file, :data:`MARKER`, saying which
command made it::

    {"format": "pkmcal-output", "command": "demo", "created": "2026-...", "pkmcal": "0.1.0"}

and the rules are:

- a folder that does not exist, or is empty (or holds nothing but a marker: a command that
  stopped on a bad input before it wrote anything), is the command's: it is created and marked;
- a folder marked by the same command is the command's again (its files of the same name are
  replaced, as they always were);
- a folder marked by another command is refused;
- a folder that is not empty and holds no marker (made before markers existed, or by hand) is
  refused, unless the command recognises it as its own (``legacy``: the demo takes back a results
  folder of an older pkmcal by its ``sessions/``);

each refusal unless ``force=True`` (``--force``), which takes the folder over and marks it anew.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable

from pkmcal.common.atomic import atomic_write

__all__ = ["MARKER", "OutputFolderError", "claim_output_folder", "output_command"]

MARKER = ".pkmcal-output.json"
"""Name of the marker file a command leaves in the results folder it writes."""

_FORMAT = "pkmcal-output"


class OutputFolderError(FileExistsError):
    """A results folder belongs to another command (or to nobody known); nothing was written.

    Attributes
    ----------
    path : pathlib.Path
        The folder.
    owner : str or None
        The command that made it, or None for an unmarked folder.
    """

    def __init__(self, message: str, *, path, owner: str | None):
        super().__init__(message)
        self.path = Path(path)
        self.owner = owner


def output_command(folder) -> str | None:
    """The command that marked ``folder`` (``"demo"``, ``"compare"``, ...), or None if it holds no valid marker.

    Parameters
    ----------
    folder : str or os.PathLike
        A results folder.
    """
    try:
        data = json.loads((Path(folder) / MARKER).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("format") != _FORMAT or not isinstance(data.get("command"), str):
        return None
    return data["command"]


def _version() -> str:
    try:
        return importlib.metadata.version("pkmcal")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def claim_output_folder(folder, command: str, *, force: bool = False,
                        legacy: Callable[[Path], bool] | None = None) -> Path:
    """Make ``folder`` the results folder of ``command``, or refuse it (see the module docstring).

    Parameters
    ----------
    folder : str or os.PathLike
        The results folder (``--out``); created with its parents if absent.
    command : str
        The command that writes it, as the user types it after ``pkmcal`` (``"demo"``).
    force : bool
        Take the folder even if another command made it (``--force``); its files of the same
        names are replaced, the others stay.
    legacy : callable, optional
        ``legacy(folder) -> bool``: whether an unmarked, non-empty folder is this command's own,
        written before markers existed.

    Returns
    -------
    pathlib.Path
        The folder, marked as ``command``'s.

    Raises
    ------
    OutputFolderError
        The folder belongs to another command, or is an unmarked folder that is not empty;
        the message names the folder, its owner and the flag that overrides the refusal.
    FileExistsError
        ``folder`` is a file.

    Examples
    --------
    >>> import tempfile
    >>> out = Path(tempfile.mkdtemp()) / "results"
    >>> claim_output_folder(out, "compare") == out and output_command(out)
    'compare'
    >>> _ = (out / "summary.md").write_text("# compare results")
    >>> claim_output_folder(out, "demo")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    pkmcal.common.outputs.OutputFolderError: results folder '...' holds the results of `pkmcal compare`; ...
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise FileExistsError(f"results folder '{folder}' is a file, not a folder; choose another --out")
    owner = output_command(folder) if folder.is_dir() else None
    entries = sorted(n for n in os.listdir(folder) if n != MARKER) if folder.is_dir() else []
    if owner != command and not force and entries:
        if owner is not None:
            raise OutputFolderError(
                f"results folder '{folder}' holds the results of `pkmcal {owner}`; `pkmcal {command}` would "
                f"replace its files. Choose another --out, or pass --force to write into it anyway (files of "
                f"the same names are replaced).", path=folder, owner=owner)
        if not (legacy is not None and legacy(folder)):
            shown = ", ".join(entries[:5]) + (", ..." if len(entries) > 5 else "")
            raise OutputFolderError(
                f"results folder '{folder}' is not empty ({shown}) and was not made by `pkmcal {command}`; "
                f"choose a new or empty --out, or pass --force to write into it anyway (files of the same "
                f"names are replaced).", path=folder, owner=None)
    if owner != command:
        folder.mkdir(parents=True, exist_ok=True)
        marker = {"format": _FORMAT, "command": command,
                  "created": datetime.now(timezone.utc).isoformat(timespec="seconds"), "pkmcal": _version()}
        atomic_write(folder / MARKER, json.dumps(marker, indent=2) + "\n")
    return folder
