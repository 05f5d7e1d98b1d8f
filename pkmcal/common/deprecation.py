"""Old import paths of modules that moved, kept for one release with a DeprecationWarning.

``import pkmcal.calibration`` (or ``from pkmcal.gcode import compensate_file``) still works:
the old name becomes an alias of the module at its new place, the very same module object,
so a monkeypatch through either name reaches the same code. The warning names the new path.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import sys
import warnings

__all__ = ["MovedModuleFinder", "install_moved_modules"]


class _AliasLoader(importlib.abc.Loader):
    def __init__(self, old: str, new: str):
        self.old, self.new = old, new
        self._spec = None

    def create_module(self, spec):
        warnings.warn(f"{self.old} has moved to {self.new}; import it from there "
                      "(the old path goes away in the next release)", DeprecationWarning, stacklevel=8)
        module = importlib.import_module(self.new)
        self._spec = module.__spec__
        return module

    def exec_module(self, module):
        # The import system stamps the alias's spec onto the module; give the module its own back.
        module.__spec__ = self._spec


class MovedModuleFinder(importlib.abc.MetaPathFinder):
    """A meta-path finder that answers the old dotted names in ``moved`` ({old: new})."""

    def __init__(self, moved: dict[str, str]):
        self.moved = dict(moved)

    def find_spec(self, fullname, path=None, target=None):
        new = self.moved.get(fullname)
        if new is None:
            return None
        return importlib.machinery.ModuleSpec(fullname, _AliasLoader(fullname, new))


def install_moved_modules(moved: dict[str, str]) -> MovedModuleFinder:
    """Put a :class:`MovedModuleFinder` for ``moved`` on ``sys.meta_path`` (once per mapping)."""
    for finder in sys.meta_path:
        if isinstance(finder, MovedModuleFinder) and finder.moved == moved:
            return finder
    finder = MovedModuleFinder(moved)
    sys.meta_path.insert(0, finder)
    return finder
