"""The ``pkmcal`` command line: one module per subcommand, each with its ``add_parser``.

Errors a user can cause end the command with exit status 2 and one line on stderr,
``pkmcal <command>: error: <message>``, the command named whole as argparse names it
(``pkmcal firmware import: error: ...``). Two things are done to the library's messages on the
way, so that they speak of what the user typed:

- a file that cannot be opened (no such file, a folder, no permission) is named with the
  option that gave it (``--map nope.json: no such file``), not as a raw ``[Errno 2]``;
- a keyword of the library that an option sets is named as the option: ``tolerance must be``
  becomes ``--tolerance must be``, ``pass dpi=300`` becomes ``pass --dpi 300``
  (:data:`LIBRARY_KEYWORDS` lists the keywords whose option has another name).
"""

from __future__ import annotations

import argparse
import errno
import os
import re
import sys
from pathlib import Path

from pkmcal import __version__
from pkmcal.cli import backlash, board, compare, compensate, demo, engrave, firmware
from pkmcal.common.outputs import MARKER
from pkmcal.session import SessionError

__all__ = ["main", "build_parser", "SUBCOMMANDS", "CommandParser", "LIBRARY_KEYWORDS", "option_message",
           "file_error_message"]

#: The subcommand modules, in the order ``pkmcal --help`` lists them.
SUBCOMMANDS = (demo, board, compare, compensate, engrave, firmware, backlash)

LIBRARY_KEYWORDS = {"home_position": "home"}
"""Library keyword -> the ``dest`` of the option that sets it, where the two names differ
(``compensate_file(home_position=...)`` is ``--home``)."""


class CommandParser(argparse.ArgumentParser):
    """An ArgumentParser that remembers its options, so that messages can name them.

    Attributes
    ----------
    options : dict
        ``dest`` -> the option as the user types it: the first long option string
        (``"--tolerance"``), or, for a positional argument, its name (``"input"``).
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.options: dict[str, str] = {}
        # The innermost subcommand's parser ends up in the namespace (a subparser's defaults win).
        self.set_defaults(cli_parser=self)

    def add_argument(self, *args, **kwargs):
        action = super().add_argument(*args, **kwargs)
        longs = [o for o in action.option_strings if o.startswith("--")]
        if action.dest not in (argparse.SUPPRESS, "help"):
            self.options.setdefault(action.dest, longs[0] if longs else
                                    action.option_strings[0] if action.option_strings else action.dest)
        return action


def build_parser() -> argparse.ArgumentParser:
    ap = CommandParser(prog="pkmcal", description="Modeless calibration of linear-delta machines.")
    ap.add_argument("--version", action="version", version=f"pkmcal {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)
    for command in SUBCOMMANDS:
        command.add_parser(sub)
    return ap


def _options(args) -> dict[str, str]:
    parser = getattr(args, "cli_parser", None)
    return dict(parser.options) if isinstance(parser, CommandParser) else {}


def option_message(message: str, options: dict[str, str]) -> str:
    """``message`` with the library keywords that options set named as those options.

    Parameters
    ----------
    message : str
        An error message of the library.
    options : dict
        ``dest`` -> option, as :attr:`CommandParser.options`.

    Only two forms are rewritten, those in which the library names its own keyword argument:
    the message's start (``"tolerance must be ..."``) and ``keyword=value`` (``"pass dpi=300"``),
    for keywords of three letters or more (``z=1.5`` is a coordinate). A field of a file
    (``field 'tolerance'``, ``rig.toml: tolerance``) is left as it is.

    Examples
    --------
    >>> option_message("tolerance must be >= 0.0002 [mm], got 0.0", {"tolerance": "--tolerance"})
    '--tolerance must be >= 0.0002 [mm], got 0.0'
    >>> option_message("the scan looks like 300 dpi: pass dpi=300", {"dpi": "--dpi"})
    'the scan looks like 300 dpi: pass --dpi 300'
    >>> option_message("home_position must be 3 finite numbers", {"home": "--home"})
    '--home must be 3 finite numbers'
    >>> option_message("or allow it with extrapolate=True (pkmcal compensate --extrapolate)",
    ...                {"extrapolate": "--extrapolate"})
    'or allow it with --extrapolate'
    >>> option_message("or allow it with extrapolate=True (--extrapolate)", {"extrapolate": "--extrapolate"})
    'or allow it with --extrapolate'
    """
    names = {dest: opt for dest, opt in options.items() if opt.startswith("--")}
    for keyword, dest in LIBRARY_KEYWORDS.items():
        if dest in names:
            names[keyword] = names[dest]
    for keyword, opt in sorted(names.items(), key=lambda kv: -len(kv[0])):
        message = re.sub(rf"^{re.escape(keyword)}(?= must\b| is\b| has\b)", opt, message)
        if len(keyword) >= 3:
            # A switch (store_true option) is named bare: "extrapolate=True" -> "--extrapolate".
            message = re.sub(rf"(?<![\w.'\"-]){re.escape(keyword)}=True\b", opt, message)
            # ... and the library's own hint for command-line users then says it twice.
            message = re.sub(rf"{re.escape(opt)} \((?:pkmcal [\w-]+ )?{re.escape(opt)}\)", opt, message)
            message = re.sub(rf"(?<![\w.'\"-]){re.escape(keyword)}=(?=\S)", f"{opt} ", message)
    return message


_WHAT = {errno.ENOENT: "no such file or folder", errno.EISDIR: "a folder, not a file",
         errno.ENOTDIR: "a part of the path is not a folder", errno.EACCES: "permission denied",
         errno.EPERM: "permission denied", errno.ENOSPC: "no space left on the device",
         errno.EROFS: "the file system is read-only"}


def file_error_message(exc: OSError, args, options: dict[str, str]) -> str:
    """The message of a file that could not be opened, naming the option that gave it.

    Parameters
    ----------
    exc : OSError
        With ``filename`` set (as raised by ``open``); without it, its own message is used.
    args : argparse.Namespace
        The parsed command line, searched for the option whose value is the file.
    options : dict
        ``dest`` -> option, as :attr:`CommandParser.options`.
    """
    name = exc.filename
    if name is None:
        return str(exc)
    where = None
    for dest, value in vars(args).items():
        values = value if isinstance(value, (list, tuple)) else [value]
        if any(isinstance(v, (str, os.PathLike)) and _same_path(v, name) for v in values):
            where = options.get(dest, dest)
            break
    what = _WHAT.get(exc.errno, exc.strerror or str(exc))
    label = f"{where} {name}" if where and where.startswith("-") else \
        f"{name} (the {where} argument)" if where else f"{name}"
    try:
        here = f" {Path.cwd()}"
    except OSError:     # the current folder was deleted
        here = ""
    hint = {errno.ENOENT: f"; check the path (a relative path is taken from the current folder{here})",
            errno.EISDIR: "; give the file inside it",
            errno.EACCES: "; check the file's permissions", errno.EPERM: "; check the file's permissions"}
    return f"{label}: {what}{hint.get(exc.errno, '')}"


def _same_path(value, name) -> bool:
    try:
        return os.fspath(value) == os.fspath(name) or Path(value).absolute() == Path(name).absolute()
    except (TypeError, ValueError):
        return False


def _new_results_folder(args) -> Path | None:
    """The folder ``--out`` names, if it does not exist yet (whether the command marks it as a results
    folder is seen afterwards, by its marker)."""
    out = getattr(args, "out", None)
    if not isinstance(out, str):
        return None
    try:
        return None if os.path.lexists(out) else Path(out)
    except (OSError, ValueError):
        return None


def _remove_if_only_marked(folder: Path | None) -> None:
    """Remove a results folder this run made that holds nothing but its marker (it stopped on a bad
    input before it wrote anything), so that a refused command leaves no trace."""
    if folder is None:
        return
    try:
        if folder.is_dir() and sorted(os.listdir(folder)) == [MARKER]:
            (folder / MARKER).unlink()
            folder.rmdir()
    except OSError:
        pass


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    options = _options(args)
    new_folder = _new_results_folder(args)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("interrupted; the sessions on disk are consistent: run again with --resume", file=sys.stderr)
        return 130
    except OSError as exc:       # FileNotFoundError, FileExistsError, IsADirectoryError, PermissionError, ...
        message = file_error_message(exc, args, options)
    except (ValueError, RuntimeError, SessionError) as exc:
        message = str(exc)
    _remove_if_only_marked(new_folder)
    # Named as argparse names its own usage errors: the whole command ("pkmcal firmware import").
    parser = getattr(args, "cli_parser", None)
    prog = parser.prog if isinstance(parser, CommandParser) else f"pkmcal {args.command}"
    print(f"{prog}: error: {option_message(message, options)}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
