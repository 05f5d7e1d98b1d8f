"""Tests for pkmcal.board: the printable chessboard and the print-scale check."""

from __future__ import annotations

import math
import os
import re
import shutil
import subprocess
import warnings
import zlib

import matplotlib as mpl
import numpy as np
import pytest
from matplotlib.figure import Figure
from matplotlib.text import Text
from PIL import Image

from pkmcal import board
from pkmcal.board import (
    PAPER_SIZES,
    BoardLayout,
    board_figure,
    board_layout,
    scale_correction,
    scale_report,
    write_board_pdf,
)

PT_PER_MM = 72.0 / 25.4
LAYOUT_CASES = [  # (square, paper, landscape, margin)
    (20.0, "A4", False, 10.0),
    (25.0, "A4", True, 10.0),
    (30.0, "A3", False, 10.0),
    (12.5, "A3", True, 5.0),
    (3.0, "A4", False, 0.0),
    (82.0, "A4", False, 10.0),
]


# ----------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------

def _media_box(data: bytes) -> list[float]:
    boxes = re.findall(rb"/MediaBox\s*\[\s*([-\d.\s]+?)\s*\]", data)
    assert len(boxes) == 1, boxes
    return [float(v) for v in boxes[0].split()]


def _content_streams(data: bytes) -> list[bytes]:
    out = []
    for m in re.finditer(rb"stream\r?\n(.*?)\r?\nendstream", data, re.S):
        try:
            out.append(zlib.decompress(m.group(1)))
        except zlib.error:
            continue
    return out


def _filled_quads(data: bytes) -> list[tuple[float, float, float, float]]:
    """Axis-aligned filled quadrilaterals (m l l l h f) of the page, as (x, y, w, h) in mm."""
    num = rb"(-?[\d.]+)"
    pat = re.compile(rb"\s+".join([num, num, rb"m", num, num, rb"l", num, num, rb"l", num, num, rb"l",
                                    rb"h", rb"f\b"]))
    quads = []
    for stream in _content_streams(data):
        for m in pat.finditer(stream):
            v = np.array([float(g) for g in m.groups()]).reshape(4, 2) / PT_PER_MM
            x0, y0 = v.min(axis=0)
            x1, y1 = v.max(axis=0)
            quads.append((x0, y0, x1 - x0, y1 - y0))
    return quads


def _inside(inner, outer, tol=1e-9) -> bool:
    return (inner[0] >= outer[0] - tol and inner[1] >= outer[1] - tol
            and inner[2] <= outer[2] + tol and inner[3] <= outer[3] + tol)


def _overlap(a, b) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _render(lay: BoardLayout, px_per_mm: float = 10.0, title: bool = True) -> np.ndarray:
    """The board figure rendered with Agg, grey levels, row 0 at the top of the sheet."""
    fig = board_figure(lay, title=title)
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    fig.set_dpi(px_per_mm * 25.4)
    canvas.draw()
    rgba = np.asarray(canvas.buffer_rgba())
    return rgba[..., :3].mean(axis=2)


def _text_boxes_mm(fig: Figure) -> list[tuple[str, tuple[float, float, float, float]]]:
    """Rendered extents of all non-empty texts, in sheet millimetres."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    renderer = canvas.get_renderer()
    k = fig.dpi / 25.4
    out = []
    for t in fig.findobj(Text):
        if not t.get_text() or not t.get_visible():
            continue
        bb = t.get_window_extent(renderer)
        out.append((t.get_text(), (bb.x0 / k, bb.y0 / k, bb.x1 / k, bb.y1 / k)))
    return out


# ----------------------------------------------------------------------------
# layout
# ----------------------------------------------------------------------------

@pytest.mark.parametrize("square, paper, landscape, nx, ny", [
    (20.0, "A4", False, 8, 12),
    (25.0, "A4", False, 6, 9),
    (25.0, "A4", True, 10, 6),
    (30.0, "A3", False, 8, 12),
    (30.0, "A3", True, 12, 8),
    (10.0, "a4", False, 16, 24),   # paper name is case-insensitive
    (41.0, "A4", False, 4, 5),     # 164 mm of room along x: exactly 4 squares
    (82.0, "A4", False, 2, 2),     # the largest square on A4 portrait
])
def test_number_of_squares(square, paper, landscape, nx, ny):
    lay = board_layout(square, paper=paper, landscape=landscape)
    assert (lay.nx, lay.ny) == (nx, ny)
    assert lay.width == pytest.approx(nx * square) and lay.height == pytest.approx(ny * square)
    assert lay.inner_corners == (nx - 1, ny - 1)
    assert lay.paper == paper.upper()


@pytest.mark.parametrize("square, paper, landscape, margin", LAYOUT_CASES)
def test_layout_fits_margins_and_rulers_clear_of_board(square, paper, landscape, margin):
    lay = board_layout(square, paper=paper, landscape=landscape, margin=margin)
    w, h = PAPER_SIZES[paper]
    if landscape:
        w, h = h, w
    assert (lay.sheet_width, lay.sheet_height) == (w, h)
    printable = (margin, margin, w - margin, h - margin)
    brd = lay.board_bbox
    assert _inside(brd, printable)
    # crop marks are also inside the margins
    reach = board.MARK_OFFSET + board.MARK_LENGTH
    assert _inside((brd[0] - reach, brd[1] - reach, brd[2] + reach, brd[3] + reach), printable)
    for ruler in (lay.ruler_x_bbox, lay.ruler_y_bbox):
        assert _inside(ruler, printable)
        assert not _overlap(ruler, brd)
    assert not _overlap(lay.ruler_x_bbox, lay.ruler_y_bbox)
    # rulers are 100 mm long, start at the board's origin, x below and y left of the board
    (xa, ya), (xb, yb) = lay.ruler_x_start, lay.ruler_x_end
    assert (xa, xb - xa, yb - ya) == (pytest.approx(brd[0]), pytest.approx(100.0), 0.0)
    assert ya < brd[1]
    (xa, ya), (xb, yb) = lay.ruler_y_start, lay.ruler_y_end
    assert (ya, yb - ya, xb - xa) == (pytest.approx(brd[1]), pytest.approx(100.0), 0.0)
    assert xa < brd[0]
    # the largest whole number of squares: one more does not fit
    assert lay.width + square > w - 2 * margin - board.RULER_BAND - board.RULER_GAP - board.MARK_ROOM
    assert lay.height + square > (h - 2 * margin - board.CAPTION_BAND - board.RULER_BAND
                                  - board.RULER_GAP - board.MARK_ROOM)


def test_colour_convention():
    lay = board_layout(20.0)
    assert not lay.is_black(0, 0)          # (i + j) even -> white
    assert lay.is_black(1, 0) and lay.is_black(0, 1) and not lay.is_black(1, 1)
    blacks = lay.black_squares()
    assert len(blacks) == lay.nx * lay.ny // 2
    x0, y0 = lay.origin
    assert (x0 + 20.0, y0, 20.0, 20.0) in blacks and (x0, y0, 20.0, 20.0) not in blacks
    with pytest.raises(IndexError):
        lay.is_black(lay.nx, 0)


def test_too_large_square_message():
    with pytest.raises(ValueError) as exc:
        board_layout(82.1, paper="A4")
    msg = str(exc.value)
    assert "82.1 mm square" in msg and "A4 portrait" in msg
    assert "largest square that fits is 82 mm" in msg
    with pytest.raises(ValueError, match=r"A3 landscape.*largest square that fits is 120.5 mm"):
        board_layout(200.0, paper="A3", landscape=True)
    # the largest square named in the message does fit
    assert (board_layout(120.5, paper="A3", landscape=True).nx,) == (3,)


@pytest.mark.parametrize("bad", [0.0, -5.0, math.nan, math.inf, True, "20", None])
def test_bad_square(bad):
    with pytest.raises(ValueError, match="square side"):
        board_layout(bad)


def test_bad_paper_and_margin():
    with pytest.raises(ValueError, match="unknown paper 'Letter'.*A4, A3"):
        board_layout(20.0, paper="Letter")
    with pytest.raises(ValueError, match="margin"):
        board_layout(20.0, margin=-1.0)
    with pytest.raises(ValueError, match="margin"):
        board_layout(20.0, margin=math.nan)
    with pytest.raises(ValueError, match="no room for the 100 mm check rulers on A4 landscape"):
        board_layout(5.0, paper="A4", landscape=True, margin=50.0)


# ----------------------------------------------------------------------------
# figure and PDF
# ----------------------------------------------------------------------------

@pytest.mark.parametrize("paper, landscape", [("A4", False), ("A4", True), ("A3", False)])
def test_figure_is_true_scale(paper, landscape):
    lay = board_layout(15.0, paper=paper, landscape=landscape)
    fig = board_figure(lay)
    w_in, h_in = fig.get_size_inches()
    assert w_in * 25.4 == pytest.approx(lay.sheet_width, abs=1e-9)
    assert h_in * 25.4 == pytest.approx(lay.sheet_height, abs=1e-9)
    (ax,) = fig.axes
    assert tuple(ax.get_position().bounds) == pytest.approx((0.0, 0.0, 1.0, 1.0))
    assert ax.get_xlim() == (0.0, lay.sheet_width) and ax.get_ylim() == (0.0, lay.sheet_height)
    # one data unit is one millimetre: at 72 dpi, 72/25.4 points
    fig.set_dpi(72)
    p = ax.transData.transform([(0.0, 0.0), (100.0, 50.0)])
    assert p[1] - p[0] == pytest.approx([100.0 * PT_PER_MM, 50.0 * PT_PER_MM])


@pytest.mark.parametrize("square, paper, landscape, margin", LAYOUT_CASES[:4])
def test_texts_stay_in_their_places(square, paper, landscape, margin):
    lay = board_layout(square, paper=paper, landscape=landscape, margin=margin)
    boxes = _text_boxes_mm(board_figure(lay))
    printable = (margin, margin, lay.sheet_width - margin, lay.sheet_height - margin)
    names = [t for t, _ in boxes]
    assert any("print at 100 % (no fit-to-page)" in t and "caliper" in t for t in names)
    assert any(f"square {board._fmt(square)} mm" in t and lay.paper in t for t in names)
    for text, bb in boxes:
        assert _inside(bb, printable, tol=0.05), (text, bb)
        assert not _overlap(bb, lay.board_bbox), (text, bb)
    x_labels = [bb for t, bb in boxes if t.isdigit() and bb[1] < lay.origin[1] - board.RULER_GAP]
    assert len(x_labels) == 11 and all(_inside(bb, lay.ruler_x_bbox, tol=0.05) for bb in x_labels)
    y_labels = [bb for t, bb in boxes if t.isdigit() and bb[1] >= lay.origin[1] - 2.0]
    assert len(y_labels) == 11 and all(_inside(bb, lay.ruler_y_bbox, tol=0.05) for bb in y_labels)


def test_no_caption():
    lay = board_layout(20.0)
    names = [t for t, _ in _text_boxes_mm(board_figure(lay, title=False))]
    assert not any("print at 100 %" in t for t in names)
    assert len(names) == 2 * 11 + 2  # ruler labels and the two ruler names


def test_render_squares_and_rulers():
    """Rendered at 10 px/mm the pixels at the square centres follow the colour convention."""
    lay = board_layout(20.0)
    k = 10.0
    img = _render(lay, px_per_mm=k)
    assert img.shape == (round(lay.sheet_height * k), round(lay.sheet_width * k))

    def grey(x_mm, y_mm):
        return img[int(round((lay.sheet_height - y_mm) * k)), int(round(x_mm * k))]

    x0, y0 = lay.origin
    for j in range(lay.ny):
        for i in range(lay.nx):
            g = grey(x0 + (i + 0.5) * lay.square, y0 + (j + 0.5) * lay.square)
            assert (g < 50) if lay.is_black(i, j) else (g > 205), (i, j, g)
    # the board edges: black square (1, 0) starts exactly at x0 + square
    assert grey(x0 + lay.square + 0.15, y0 + 10.0) < 50
    assert grey(x0 + lay.square - 0.15, y0 + 10.0) > 205
    # ruler ticks: the 10 mm ticks of the x ruler are 5 mm long, the 1 mm ticks 2 mm
    xs, ys = lay.ruler_x_start
    col = lambda xm: img[int(round((lay.sheet_height - ys) * k)):, int(round(xm * k))]  # noqa: E731
    for xm, length in ((xs + 10.0, 5.0), (xs + 15.0, 3.5), (xs + 11.0, 2.0)):
        dark = np.flatnonzero(col(xm)[: int(5.8 * k)] < 128)  # labels start 6 mm down
        assert dark.size and abs((dark.max() - dark.min() + 1) / k - length) < 0.25, (xm, dark)
    # nothing is drawn in the margins
    m = int(lay.margin * k) - 1
    assert img[:m].min() > 250 and img[-m:].min() > 250
    assert img[:, :m].min() > 250 and img[:, -m:].min() > 250


def test_render_png_for_inspection(tmp_path):
    """Also writes the sheet as PNG (matplotlib cannot read PDF back) and checks it."""
    lay = board_layout(25.0, paper="A4", landscape=True)
    fig = board_figure(lay)
    out = tmp_path / "board.png"
    fig.savefig(out, dpi=100)
    with Image.open(out) as im:
        assert abs(im.size[0] - lay.sheet_width / 25.4 * 100) < 1
        assert abs(im.size[1] - lay.sheet_height / 25.4 * 100) < 1
        arr = np.asarray(im.convert("L"))
    # half the squares are black (plus ticks, text and up to a pixel of raster rounding per edge)
    assert (arr < 128).mean() == pytest.approx(lay.nx * lay.ny // 2 * 625.0 / (297 * 210), abs=0.03)


def test_pdf_page_and_content(tmp_path):
    path = tmp_path / "board.pdf"
    lay = write_board_pdf(path, 20.0, paper="A4")
    data = path.read_bytes()
    assert data.startswith(b"%PDF-")
    x0, y0, x1, y1 = _media_box(data)
    assert (x0, y0) == (0.0, 0.0)
    assert x1 == pytest.approx(595.28, abs=0.01) and y1 == pytest.approx(841.89, abs=0.01)
    assert b"/FontFile2" in data and b"/Type3" not in data      # embedded TrueType
    assert b"CreationDate" not in data and b"ModDate" not in data
    # the black squares are in the page stream at true scale: 1 mm = 72/25.4 pt
    quads = sorted(q for q in _filled_quads(data) if q[2] < lay.sheet_width - 1.0)
    expected = sorted(lay.black_squares())
    assert len(quads) == len(expected)
    np.testing.assert_allclose(np.array(quads), np.array(expected), atol=1e-4)


def test_pdf_a3_landscape_media_box(tmp_path):
    path = tmp_path / "a3.pdf"
    write_board_pdf(path, 30.0, paper="A3", landscape=True)
    x0, y0, x1, y1 = _media_box(path.read_bytes())
    assert x1 == pytest.approx(420 * PT_PER_MM, abs=0.01) and y1 == pytest.approx(297 * PT_PER_MM, abs=0.01)


def test_pdf_same_bytes_and_atomic(tmp_path):
    a = tmp_path / "a.pdf"
    b = tmp_path / "sub" / "b.pdf"   # missing folders are created
    write_board_pdf(a, 12.5, paper="A3", landscape=True, margin=7.0)
    write_board_pdf(b, 12.5, paper="A3", landscape=True, margin=7.0)
    first = a.read_bytes()
    assert first == b.read_bytes()
    write_board_pdf(a, 12.5, paper="A3", landscape=True, margin=7.0)   # overwrite in place
    assert a.read_bytes() == first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.pdf", "sub"]  # no temp files left


def test_pdf_failed_write_keeps_old_file(tmp_path, monkeypatch):
    path = tmp_path / "board.pdf"
    write_board_pdf(path, 20.0)
    before = path.read_bytes()

    def boom(self, *args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(Figure, "savefig", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        write_board_pdf(path, 30.0)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["board.pdf"]


def test_pdf_bad_square_writes_nothing(tmp_path):
    with pytest.raises(ValueError, match="too large"):
        write_board_pdf(tmp_path / "x.pdf", 500.0)
    assert list(tmp_path.iterdir()) == []


def test_global_rcparams_untouched(tmp_path):
    before = mpl.rcParams["pdf.fonttype"], mpl.rcParams["font.family"]
    write_board_pdf(tmp_path / "b.pdf", 20.0)
    assert (mpl.rcParams["pdf.fonttype"], mpl.rcParams["font.family"]) == before


@pytest.mark.skipif(shutil.which("pdftoppm") is None, reason="pdftoppm (poppler) not installed")
def test_pdf_rasterised_by_poppler(tmp_path):
    path = tmp_path / "board.pdf"
    lay = write_board_pdf(path, 20.0)
    subprocess.run(["pdftoppm", "-r", "254", "-gray", "-png", "-singlefile", os.fspath(path),
                    os.fspath(tmp_path / "page")], check=True)
    with Image.open(tmp_path / "page.png") as im:
        img = np.asarray(im.convert("L"), dtype=float)
    k = 10.0  # 254 dpi = 10 px/mm; poppler may round the page up by a pixel
    assert abs(img.shape[0] - lay.sheet_height * k) <= 1 and abs(img.shape[1] - lay.sheet_width * k) <= 1
    x0, y0 = lay.origin
    for j in range(lay.ny):
        for i in range(lay.nx):
            r = int(round((lay.sheet_height - y0 - (j + 0.5) * lay.square) * k))
            c = int(round((x0 + (i + 0.5) * lay.square) * k))
            assert (img[r, c] < 50) if lay.is_black(i, j) else (img[r, c] > 205)
    # black square (1, 0) spans x0 + 20 .. x0 + 40 mm on the page: 200 px within a pixel
    r = int(round((lay.sheet_height - y0 - 10.0) * k))
    dark = np.flatnonzero(img[r] < 128)
    first = dark[(dark > (x0 + 10.0) * k) & (dark < (x0 + 45.0) * k)]
    assert abs(first.min() - (x0 + 20.0) * k) <= 1 and abs(first.max() + 1 - (x0 + 40.0) * k) <= 1


# ----------------------------------------------------------------------------
# scale correction
# ----------------------------------------------------------------------------

def test_scale_correction_values():
    assert scale_correction(100.0, 100.0) == (1.0, 1.0)
    sx, sy = scale_correction(100.2, 97.0)
    assert sx == pytest.approx(1.002) and sy == pytest.approx(0.97)
    assert scale_correction(50.5, 49.0, nominal=50.0) == pytest.approx((1.01, 0.98))
    assert scale_correction(80.0, 120.0) == pytest.approx((0.8, 1.2))   # bounds included
    assert all(isinstance(v, float) for v in scale_correction(np.float64(99.0), 101))
    # usage: true square side per axis
    assert 20.0 * sy == pytest.approx(19.4)


@pytest.mark.parametrize("mx, my, axis", [(0.0, 100.0, "x"), (100.0, -3.0, "y"), (math.nan, 100.0, "x"),
                                           (100.0, math.inf, "y"), ("100", 100.0, "x"), (True, 100.0, "x")])
def test_scale_correction_bad_values(mx, my, axis):
    with pytest.raises(ValueError, match=f"measured {axis} ruler length"):
        scale_correction(mx, my)


@pytest.mark.parametrize("mx, my, axis", [(50.0, 100.0, "x"), (100.0, 79.9, "y"), (120.1, 100.0, "x"),
                                           (100.0, 1000.0, "y")])
def test_scale_correction_implausible(mx, my, axis):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(ValueError) as exc:
            scale_correction(mx, my)
    msg = str(exc.value)
    assert f"the {axis} ruler" in msg and "probably misread" in msg and "0.8..1.2" in msg


def test_scale_correction_bad_nominal():
    with pytest.raises(ValueError, match="nominal"):
        scale_correction(100.0, 100.0, nominal=0.0)


def test_scale_report():
    text = scale_report(100.0, 97.0, square=20.0)
    assert "x: measured 100.00 mm / 100 mm nominal -> scale 1.0000 (exact)" in text
    assert "y: measured 97.00 mm / 100 mm nominal -> scale 0.9700 (3.00 % small)" in text
    assert "true square side: x 20.0000 mm, y 19.4000 mm" in text
    assert "print_scale = (1.0000, 0.9700)" in text
    assert "large" in scale_report(101.0, 100.0)
    with pytest.raises(ValueError, match="misread"):
        scale_report(10.0, 100.0)


# ----------------------------------------------------------------------------
# the cli subcommand, once it is wired into pkmcal.cli
# ----------------------------------------------------------------------------

def _cli_has_board() -> bool:
    from pkmcal import cli

    try:
        ap = cli.build_parser()
        sub = next(a for a in ap._actions if a.__class__.__name__ == "_SubParsersAction")
        return "board" in sub.choices
    except Exception:  # pragma: no cover
        return False


@pytest.mark.skipif(not _cli_has_board(), reason="pkmcal.cli has no board subcommand yet")
def test_cli_board(tmp_path, capsys):
    from pkmcal.cli import main

    out = tmp_path / "board.pdf"
    assert main(["board", "--square", "20", "--paper", "a4", "-o", str(out)]) == 0
    assert out.read_bytes().startswith(b"%PDF")
    assert "8 x 12 squares" in capsys.readouterr().out
    assert main(["board", "--check", "--ruler-x", "100", "--ruler-y", "97"]) == 0
    assert "scale 0.9700" in capsys.readouterr().out
    assert main(["board", "--check", "--ruler-x", "10", "--ruler-y", "97"]) == 2
    assert "misread" in capsys.readouterr().err
    assert main(["board", "--square", "500", "-o", str(tmp_path / "x.pdf")]) == 2
    assert "largest square" in capsys.readouterr().err
