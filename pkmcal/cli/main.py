"""The ``pkmcal`` command line: one module per subcommand, each with its ``add_parser``."""

from __future__ import annotations

import argparse
import sys

from pkmcal.cli import board, compare, compensate, demo, engrave, firmware
from pkmcal.session import SessionError

__all__ = ["main", "build_parser", "SUBCOMMANDS"]

#: The subcommand modules, in the order ``pkmcal --help`` lists them.
SUBCOMMANDS = (demo, board, compare, compensate, engrave, firmware)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="pkmcal", description="Modeless calibration of linear-delta machines.")
    sub = ap.add_subparsers(dest="command", required=True)
    for command in SUBCOMMANDS:
        command.add_parser(sub)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("interrupted; the sessions on disk are consistent: run again with --resume", file=sys.stderr)
        return 130
    except (ValueError, FileExistsError, FileNotFoundError, RuntimeError, SessionError) as exc:
        print(f"pkmcal {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
