"""Real bed meshes of delta printers shipped with the repository (``data/heightmaps/``, CC0-1.0).

Klipper profiles measured by other people on FLSUN delta printers (see
``data/heightmaps/SOURCES.md`` for the attribution). They are real z error maps
of linear-delta machines: test data for the firmware readers and for comparing
fitting schemes on something that is not simulated. The files live in the
repository's data folder, not in the package, so an installed wheel has none.
"""

from __future__ import annotations

from pathlib import Path

from pkmcal.errormap import ErrorMap
from pkmcal.export.firmware import load_firmware_map

__all__ = ["REAL_MAPS_DIR", "list_real_maps", "real_map_path", "load_real_map"]

REAL_MAPS_DIR = Path(__file__).resolve().parents[2] / "data" / "heightmaps"
"""Where the maps are: ``<repository>/data/heightmaps``."""

_SUFFIXES = (".cfg", ".csv")


def _folder() -> Path:
    if not REAL_MAPS_DIR.is_dir():
        raise FileNotFoundError(f"the real height maps folder {REAL_MAPS_DIR} does not exist; the maps ship with "
                                "the pkmcal repository (data/heightmaps/), not with an installed package: "
                                "work from a clone of the repository")
    return REAL_MAPS_DIR


def list_real_maps() -> list[str]:
    """Names of the real maps (file names without the suffix), sorted.

    Raises
    ------
    FileNotFoundError
        If the data folder is absent (e.g. an installed wheel); the message names it.
    """
    return sorted(p.stem for p in _folder().iterdir() if p.suffix in _SUFFIXES and p.is_file())


def real_map_path(name: str) -> Path:
    """The file of a real map.

    Raises
    ------
    FileNotFoundError
        If the folder or the map is missing (the message lists the maps).
    """
    folder = _folder()
    for suffix in _SUFFIXES:
        p = folder / f"{name}{suffix}"
        if p.is_file():
            return p
    raise FileNotFoundError(f"no real map {name!r} in {folder}; the maps are: {', '.join(list_real_maps())}")


def load_real_map(name: str) -> ErrorMap:
    """A real map as a z error map, the round-bed padding masked.

    Parameters
    ----------
    name : str
        One of :func:`list_real_maps`.

    Returns
    -------
    ErrorMap
        Direction "z", deviation = the firmware's mesh value (Δz^d) [mm] at the
        probed nodes; padded nodes are NaN with flag ``"padded"``;
        ``meta["source"]`` is the file and ``meta["real_map"]`` the name.
    """
    emap = load_firmware_map(real_map_path(name))
    emap.meta["real_map"] = name
    return emap
