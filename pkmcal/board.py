"""A printable chessboard at true scale, with rulers to check the print.

The x-y step of the calibration (paper, sections 2.2 and 3.3) locates the
laser spot relative to the corners of a printed chessboard whose square side
is taken as ground truth.  A printer that scales the page -- "fit to page",
or a slightly off paper feed -- makes that ground truth wrong: the paper found
its printed board about 3 % short along y, which showed up as a global error
of the verification.  This module therefore prints the board together with
two 100 mm rulers (one along x, one along y), and turns the caliper readings
of the printed rulers into a per-axis scale correction.

Conventions
-----------
* Sheet coordinates are millimetres with the origin at the lower-left corner
  of the sheet as it is printed (landscape sheets are wider than tall), x to
  the right and y up.
* The board's origin is its lower-left corner.  Square ``(i, j)`` is the
  ``i``-th square along x and the ``j``-th along y counted from that corner;
  it is **white (unprinted) when i + j is even** and black otherwise, so
  square ``(0, 0)`` at the origin is white.  The thin crop marks outside the
  four corners extend the board's edges, so the white border squares can be
  cut or measured exactly.
* The x ruler runs below the board and the y ruler to its left; both start
  (their ``0`` tick) at the board's origin, on the lines through its edges.
* The print scale of an axis is ``printed / nominal``: a ruler measured as
  97.0 mm gives 0.97, and the true square side along that axis is
  ``square * scale``.  The simulator's ``BoardSpec.print_scale`` has the same
  meaning (printed / nominal).

Examples
--------
>>> from pkmcal.board import board_layout, scale_correction
>>> lay = board_layout(20.0)               # 20 mm squares on A4 portrait
>>> (lay.nx, lay.ny), (lay.width, lay.height)
((8, 12), (160.0, 240.0))
>>> lay.inner_corners                       # e.g. OpenCV's patternSize
(7, 11)
>>> sx, sy = scale_correction(100.0, 97.0)  # caliper readings of the rulers
>>> round(20.0 * sx, 6), round(20.0 * sy, 6)  # true square side along x, y
(20.0, 19.4)
"""

from __future__ import annotations

import math
import os
import pathlib
from dataclasses import dataclass

import matplotlib as mpl
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.figure import Figure

from pkmcal.common.atomic import atomic_open
from pkmcal.common.checks import non_negative, positive

__all__ = [
    "PAPER_SIZES",
    "RULER_LENGTH",
    "MIN_SQUARES",
    "SCALE_RANGE",
    "BoardLayout",
    "board_layout",
    "board_figure",
    "write_board_pdf",
    "scale_correction",
    "scale_report",
]

MM_PER_INCH = 25.4

#: Portrait sheet sizes (width, height) [mm], ISO 216.
PAPER_SIZES: dict[str, tuple[float, float]] = {"A4": (210.0, 297.0), "A3": (297.0, 420.0)}

#: Length of each check ruler [mm].
RULER_LENGTH = 100.0

#: Fewest squares per axis for a board (one inner corner, both colours per row).
MIN_SQUARES = 2

#: Plausible print scales; anything outside is taken as a misread ruler.
SCALE_RANGE = (0.8, 1.2)

# Geometry of the sheet furniture [mm].  The layout reserves all of it
# whether or not a caption is drawn, so a layout does not depend on ``title``.
RULER_BAND = 12.0      # depth of a ruler: baseline, ticks and labels
RULER_GAP = 8.0        # board edge to ruler baseline (holds the crop marks)
MARK_ROOM = 6.0        # room for the crop marks on the top and right sides
CAPTION_BAND = 10.0    # two caption lines below the x ruler
LABEL_OVERHANG = 3.0   # half the width of the "100" label past the ruler end
MARK_OFFSET = 1.5      # gap between a board corner and its crop marks
MARK_LENGTH = 4.0      # length of a crop mark
TICK_1, TICK_5, TICK_10 = 2.0, 3.5, 5.0   # tick lengths every 1, 5, 10 mm
LABEL_PAD = 1.0        # tick end to label
LINE_WIDTH_PT = 0.3    # crop marks and ruler lines [pt] (~0.1 mm)
LABEL_SIZE_PT = 6.0
CAPTION_SIZE_PT = 7.0
NAME_SIZE_PT = 5.0
NAME_OFFSET = 2.8     # label top to ruler-name top [mm]

_CREATOR = "pkmcal"
_EPS = 1e-9


@dataclass(frozen=True)
class BoardLayout:
    """Where everything goes on the sheet; all lengths in mm, sheet coordinates.

    Attributes
    ----------
    square : float
        Nominal square side.
    paper : str
        ``"A4"`` or ``"A3"``.
    landscape : bool
        Sheet turned to landscape.
    margin : float
        Empty border kept on every side of the sheet.
    sheet_width, sheet_height : float
        Sheet size as printed (swapped for landscape).
    nx, ny : int
        Whole squares along x and y.
    origin : tuple of float
        The board's lower-left corner (its origin) on the sheet.
    ruler_x_start, ruler_x_end : tuple of float
        Baseline of the x ruler (0 and 100 mm ticks), below the board; its
        ticks and labels hang downwards, away from the board.
    ruler_y_start, ruler_y_end : tuple of float
        Baseline of the y ruler, left of the board; ticks and labels point left.
    """

    square: float
    paper: str
    landscape: bool
    margin: float
    sheet_width: float
    sheet_height: float
    nx: int
    ny: int
    origin: tuple[float, float]
    ruler_x_start: tuple[float, float]
    ruler_x_end: tuple[float, float]
    ruler_y_start: tuple[float, float]
    ruler_y_end: tuple[float, float]

    @property
    def width(self) -> float:
        """Board size along x [mm]."""
        return self.nx * self.square

    @property
    def height(self) -> float:
        """Board size along y [mm]."""
        return self.ny * self.square

    @property
    def inner_corners(self) -> tuple[int, int]:
        """Inner corners along x and y (OpenCV's ``patternSize``)."""
        return self.nx - 1, self.ny - 1

    @property
    def board_bbox(self) -> tuple[float, float, float, float]:
        """The board as ``(xmin, ymin, xmax, ymax)`` on the sheet."""
        x0, y0 = self.origin
        return x0, y0, x0 + self.width, y0 + self.height

    @property
    def ruler_x_bbox(self) -> tuple[float, float, float, float]:
        """Extent of the x ruler with its ticks and labels, ``(xmin, ymin, xmax, ymax)``."""
        (xa, y), (xb, _) = self.ruler_x_start, self.ruler_x_end
        return xa - LABEL_OVERHANG, y - RULER_BAND, xb + LABEL_OVERHANG, y

    @property
    def ruler_y_bbox(self) -> tuple[float, float, float, float]:
        """Extent of the y ruler with its ticks and labels, ``(xmin, ymin, xmax, ymax)``."""
        (x, ya), (_, yb) = self.ruler_y_start, self.ruler_y_end
        return x - RULER_BAND, ya - LABEL_OVERHANG, x, yb + LABEL_OVERHANG

    @property
    def caption_origin(self) -> tuple[float, float]:
        """Left end of the upper caption line's baseline area (caption below the x ruler)."""
        return self.margin, self.ruler_x_bbox[1] - CAPTION_BAND / 2.0

    @property
    def paper_name(self) -> str:
        """E.g. ``"A4 portrait"``."""
        return f"{self.paper} {'landscape' if self.landscape else 'portrait'}"

    def is_black(self, i: int, j: int) -> bool:
        """Whether square ``(i, j)`` (from the origin corner) is black: ``(i + j)`` odd."""
        if not (0 <= i < self.nx and 0 <= j < self.ny):
            raise IndexError(f"square ({i}, {j}) is outside the {self.nx} x {self.ny} board")
        return (i + j) % 2 == 1

    def black_squares(self) -> list[tuple[float, float, float, float]]:
        """The black squares as ``(x, y, width, height)`` on the sheet, row by row."""
        x0, y0 = self.origin
        s = self.square
        return [(x0 + i * s, y0 + j * s, s, s)
                for j in range(self.ny) for i in range(self.nx) if (i + j) % 2 == 1]


def _paper(paper) -> str:
    key = str(paper).strip().upper()
    if key not in PAPER_SIZES:
        raise ValueError(f"unknown paper {paper!r}; choose one of {', '.join(PAPER_SIZES)}")
    return key


def _fmt(v: float) -> str:
    """A length without needless decimals: 25 -> '25', 12.5 -> '12.5'."""
    return f"{v:.3f}".rstrip("0").rstrip(".")


def board_layout(square: float, paper: str = "A4", landscape: bool = False,
                 margin: float = 10.0) -> BoardLayout:
    """Lay out the largest whole-square chessboard that fits on the sheet.

    Inside the ``margin`` the sheet holds, from the bottom up, a caption
    band, the x ruler and the board; from the left, the y ruler and the
    board; and a little room for the crop marks above and right of the
    board.  The board (with its rulers) is centred in what is left over.

    Parameters
    ----------
    square : float
        Square side [mm], > 0.
    paper : {"A4", "A3"}
        Sheet size (case-insensitive).
    landscape : bool
        Turn the sheet to landscape (x along the long side).
    margin : float
        Empty border on every side [mm], >= 0 (most printers cannot print
        the outer ~5 mm).

    Returns
    -------
    BoardLayout

    Raises
    ------
    ValueError
        If ``square`` is not positive, the paper is unknown, the margin is
        negative or leaves no room for the 100 mm rulers, or fewer than
        ``MIN_SQUARES`` squares fit along an axis (the message names the
        largest square that fits).
    """
    s = positive(square, "square side", unit="mm", strict=True)
    key = _paper(paper)
    m = non_negative(margin, "margin", unit="mm", hint="the empty border on every side", strict=True)
    w, h = PAPER_SIZES[key]
    if landscape:
        w, h = h, w
    name = f"{key} {'landscape' if landscape else 'portrait'}"

    # room in front of the board: ruler band + gap on the left/bottom
    lead_x = RULER_BAND + RULER_GAP
    lead_y = CAPTION_BAND + RULER_BAND + RULER_GAP
    room_x = w - 2.0 * m - lead_x   # for the board and its right-hand crop marks
    room_y = h - 2.0 * m - lead_y
    need = RULER_LENGTH + LABEL_OVERHANG
    if room_x < need - _EPS or room_y < need - _EPS:
        raise ValueError(
            f"a {_fmt(m)} mm margin leaves no room for the {_fmt(RULER_LENGTH)} mm check rulers on "
            f"{name} paper; use a smaller margin (at most "
            f"{_fmt(math.floor((min(w - lead_x, h - lead_y) - need) / 2.0 * 10) / 10)} mm)")
    avail_x = room_x - MARK_ROOM
    avail_y = room_y - MARK_ROOM
    nx = int(math.floor(avail_x / s + _EPS))
    ny = int(math.floor(avail_y / s + _EPS))
    if nx < MIN_SQUARES or ny < MIN_SQUARES:
        largest = math.floor(min(avail_x, avail_y) / MIN_SQUARES * 10.0 + _EPS) / 10.0
        raise ValueError(
            f"a {_fmt(s)} mm square is too large for {name} paper with a {_fmt(m)} mm margin "
            f"(only {nx} x {ny} squares fit, at least {MIN_SQUARES} x {MIN_SQUARES} are needed); "
            f"the largest square that fits is {_fmt(largest)} mm")
    bw, bh = nx * s, ny * s
    # centre the group (rulers + board + crop-mark room) in the leftover space
    used_x = max(bw + MARK_ROOM, need)
    used_y = max(bh + MARK_ROOM, need)
    x0 = m + lead_x + (room_x - used_x) / 2.0
    y0 = m + lead_y + (room_y - used_y) / 2.0
    yr = y0 - RULER_GAP
    xr = x0 - RULER_GAP
    return BoardLayout(
        square=s, paper=key, landscape=bool(landscape), margin=m, sheet_width=w, sheet_height=h,
        nx=nx, ny=ny, origin=(x0, y0),
        ruler_x_start=(x0, yr), ruler_x_end=(x0 + RULER_LENGTH, yr),
        ruler_y_start=(xr, y0), ruler_y_end=(xr, y0 + RULER_LENGTH),
    )


def _rc() -> dict:
    """Settings that fix the look and the bytes regardless of the user's matplotlibrc."""
    return {"pdf.fonttype": 42, "ps.fonttype": 42, "pdf.compression": 6,
            "text.usetex": False, "font.family": "sans-serif", "font.sans-serif": ["DejaVu Sans"],
            "path.snap": False, "path.simplify": False, "text.antialiased": True,
            "svg.hashsalt": _CREATOR}


def _ruler_segments(start, along: int, outward: tuple[float, float]):
    """Baseline and tick segments of a ruler; ``along`` 0 = x, 1 = y."""
    x, y = start
    ox, oy = outward
    end = (x + RULER_LENGTH, y) if along == 0 else (x, y + RULER_LENGTH)
    segs = [[(x, y), end]]
    for k in range(int(RULER_LENGTH) + 1):
        n = TICK_10 if k % 10 == 0 else TICK_5 if k % 5 == 0 else TICK_1
        px, py = (x + k, y) if along == 0 else (x, y + k)
        segs.append([(px, py), (px + ox * n, py + oy * n)])
    return segs


def board_figure(layout: BoardLayout, title: bool = True) -> Figure:
    """The board sheet as a matplotlib figure at true scale (no pyplot).

    The figure is exactly the sheet size in inches and one axes fills it
    with data units of millimetres, so saved at any dpi (or as PDF) one data
    unit is one millimetre on the page.  Black squares are filled polygons
    without outline (white is the bare paper); crop marks and rulers are
    ~0.1 mm lines with butt caps.

    Parameters
    ----------
    layout : BoardLayout
        From :func:`board_layout`.
    title : bool
        Draw the caption (square side, paper, printing and measuring hints).
    """
    lay = layout
    w, h = lay.sheet_width, lay.sheet_height
    with mpl.rc_context(_rc()):
        fig = Figure(figsize=(w / MM_PER_INCH, h / MM_PER_INCH), dpi=72, frameon=False)
        ax = fig.add_axes((0.0, 0.0, 1.0, 1.0), label="board")
        ax.set_axis_off()
        ax.set_autoscale_on(False)
        ax.margins(0.0)
        ax.set_xlim(0.0, w)
        ax.set_ylim(0.0, h)

        polys = [[(x, y), (x + dx, y), (x + dx, y + dy), (x, y + dy)]
                 for x, y, dx, dy in lay.black_squares()]
        squares = PolyCollection(polys, closed=True, facecolors="black", edgecolors="none",
                                 linewidths=0.0, antialiaseds=False, snap=False, label="squares")
        ax.add_collection(squares, autolim=False)

        line = dict(colors="black", linewidths=LINE_WIDTH_PT, capstyle="butt", snap=False)
        x0, y0, x1, y1 = lay.board_bbox
        a, b = MARK_OFFSET, MARK_OFFSET + MARK_LENGTH
        marks = []
        for cx, sx in ((x0, -1.0), (x1, 1.0)):
            for cy, sy in ((y0, -1.0), (y1, 1.0)):
                marks.append([(cx, cy + sy * a), (cx, cy + sy * b)])   # extends the vertical edge
                marks.append([(cx + sx * a, cy), (cx + sx * b, cy)])   # extends the horizontal edge
        ax.add_collection(LineCollection(marks, label="crop marks", **line), autolim=False)

        rx = _ruler_segments(lay.ruler_x_start, 0, (0.0, -1.0))
        ry = _ruler_segments(lay.ruler_y_start, 1, (-1.0, 0.0))
        ax.add_collection(LineCollection(rx, label="ruler x", **line), autolim=False)
        ax.add_collection(LineCollection(ry, label="ruler y", **line), autolim=False)
        text = dict(fontsize=LABEL_SIZE_PT, color="black")
        xs, ys = lay.ruler_x_start
        for k in range(0, int(RULER_LENGTH) + 1, 10):
            ax.text(xs + k, ys - TICK_10 - LABEL_PAD, f"{k}", ha="center", va="top", **text)
        xs, ys = lay.ruler_y_start
        for k in range(0, int(RULER_LENGTH) + 1, 10):
            ax.text(xs - TICK_10 - LABEL_PAD, ys + k, f"{k}", ha="right", va="center", **text)
        # axis names in the middle of the ruler bands, beyond the labels
        xs, ys = lay.ruler_x_start
        ax.text(xs + RULER_LENGTH / 2.0, ys - TICK_10 - LABEL_PAD - NAME_OFFSET, "x ruler [mm]",
                ha="center", va="top", fontsize=NAME_SIZE_PT, color="black")
        xs, ys = lay.ruler_y_start
        ax.text(xs - TICK_10 - LABEL_PAD - NAME_OFFSET - 1.0, ys + RULER_LENGTH / 2.0, "y ruler [mm]",
                ha="right", va="center", rotation=90, fontsize=NAME_SIZE_PT, color="black")

        if title:
            cx, cy = lay.caption_origin
            line1 = (f"pkmcal chessboard: square {_fmt(lay.square)} mm, {lay.nx} x {lay.ny} squares "
                     f"(board {_fmt(lay.width)} x {_fmt(lay.height)} mm), {lay.paper_name}; "
                     f"origin = lower-left corner, square (0, 0) white")
            line2 = ("print at 100 % (no fit-to-page); measure both rulers with a caliper "
                     "(pkmcal board --check --ruler-x MM --ruler-y MM)")
            ax.text(cx, cy + 0.6, line1, ha="left", va="bottom", fontsize=CAPTION_SIZE_PT,
                    color="black")
            ax.text(cx, cy - 0.6, line2, ha="left", va="top", fontsize=CAPTION_SIZE_PT,
                    color="black")
    return fig


def _atomic_write(fig: Figure, path: pathlib.Path, **kwargs) -> None:
    """Save ``fig`` to a temporary file next to ``path``, then rename it over ``path``."""
    with atomic_open(path) as fh:
        fig.savefig(fh, **kwargs)


def write_board_pdf(path: str | os.PathLike, square: float, paper: str = "A4",
                    landscape: bool = False, margin: float = 10.0,
                    title: bool = True) -> BoardLayout:
    """Write the chessboard sheet as a vector PDF at true scale.

    Printed at 100 % ("actual size", no fit-to-page) one millimetre in the
    file is one millimetre on paper: the page (MediaBox) is exactly the
    sheet, nothing is cropped or padded.  Fonts are embedded as TrueType and
    the metadata carries no dates, so the same arguments give the same bytes
    (with the same matplotlib and fonts).  The file is written to a
    temporary file in the target folder and renamed over ``path``, so a
    failure never leaves a partial file; missing folders are created and an
    existing file is replaced.

    After printing, measure both rulers with a caliper and pass the readings
    to :func:`scale_correction`.

    Parameters
    ----------
    path : str or os.PathLike
        Output file (e.g. ``"board.pdf"``).
    square, paper, landscape, margin
        As for :func:`board_layout`.
    title : bool
        Print the caption below the x ruler.

    Returns
    -------
    BoardLayout
        The layout that was drawn.
    """
    lay = board_layout(square, paper=paper, landscape=landscape, margin=margin)
    fig = board_figure(lay, title=title)
    metadata = {"Creator": _CREATOR, "Producer": _CREATOR, "CreationDate": None, "ModDate": None,
                "Title": f"chessboard {_fmt(lay.square)} mm {lay.paper_name}"}
    with mpl.rc_context(_rc()):
        _atomic_write(fig, pathlib.Path(path), format="pdf", metadata=metadata, dpi=72,
                      bbox_inches=None, facecolor="none", edgecolor="none")
    return lay


def scale_correction(measured_x: float, measured_y: float,
                     nominal: float = RULER_LENGTH) -> tuple[float, float]:
    """Per-axis print scale from caliper readings of the two printed rulers.

    Measure from the 0 to the 100 tick of each ruler (the centre of one tick
    line to the centre of the other).  The scale is ``measured / nominal``
    per axis: printed length over intended length, the meaning of the
    simulator's ``BoardSpec.print_scale``.  Use it as the true square side:
    ``square * sx`` along x and ``square * sy`` along y (the paper's board,
    ~3 % short in y, had ``sy`` ~ 0.97).

    Parameters
    ----------
    measured_x, measured_y : float
        Measured length of the x and y ruler [mm], > 0.
    nominal : float
        Nominal ruler length [mm] (100).

    Returns
    -------
    (sx, sy) : tuple of float

    Raises
    ------
    ValueError
        For a non-positive or non-finite value, or a scale outside
        ``SCALE_RANGE`` (0.8..1.2): such a reading is far more likely a
        misread ruler (or a page printed at the wrong size) than a printer
        error, so it is refused instead of silently used.
    """
    n = positive(nominal, "nominal ruler length", unit="mm", strict=True)
    scales = []
    for axis, value in (("x", measured_x), ("y", measured_y)):
        v = positive(value, f"measured {axis} ruler length", unit="mm", strict=True,
                     hint=f"measure the printed ruler from its 0 to its {_fmt(n)} tick")
        sc = v / n
        lo, hi = SCALE_RANGE
        if not (lo <= sc <= hi):
            raise ValueError(
                f"the {axis} ruler measured {_fmt(v)} mm against {_fmt(n)} mm nominal, a print scale of "
                f"{sc:.3f}, outside the plausible {lo}..{hi}: the ruler was probably misread (measure "
                f"from its 0 to its {_fmt(n)} tick) or the page was not printed at 100 %")
        scales.append(sc)
    return scales[0], scales[1]


def scale_report(measured_x: float, measured_y: float, square: float | None = None,
                 nominal: float = RULER_LENGTH) -> str:
    """Human-readable per-axis scale correction (what ``pkmcal board --check`` prints).

    Parameters
    ----------
    measured_x, measured_y, nominal
        As for :func:`scale_correction`.
    square : float, optional
        Nominal square side [mm]; if given, the true side per axis is added.
    """
    sx, sy = scale_correction(measured_x, measured_y, nominal=nominal)
    n = float(nominal)
    lines = []
    for axis, value, sc in (("x", measured_x, sx), ("y", measured_y, sy)):
        dev = (sc - 1.0) * 100.0
        how = "exact" if abs(dev) < 0.005 else f"{abs(dev):.2f} % {'large' if dev > 0 else 'small'}"
        lines.append(f"{axis}: measured {float(value):.2f} mm / {_fmt(n)} mm nominal -> "
                     f"scale {sc:.4f} ({how})")
    if square is not None:
        s = positive(square, "square side", unit="mm", strict=True)
        lines.append(f"true square side: x {s * sx:.4f} mm, y {s * sy:.4f} mm "
                     f"(nominal {_fmt(s)} mm)")
    lines.append(f"print_scale = ({sx:.4f}, {sy:.4f})  # printed / nominal, per axis")
    return "\n".join(lines)
