"""The ``pkmcal`` command: :func:`pkmcal.cli.main.main` and one module per subcommand."""

from pkmcal.cli.main import main

__all__ = ["main"]
