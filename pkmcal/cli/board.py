"""``pkmcal board``: a printable chessboard at true scale, and the check of a print's scale."""

from __future__ import annotations

from pkmcal.board import scale_report, write_board_pdf
from pkmcal.common.paths import check_output, writing

__all__ = ["add_parser"]


def _board(args) -> int:
    if args.check:
        if args.ruler_x is None or args.ruler_y is None:
            raise ValueError("--check needs both --ruler-x and --ruler-y: the lengths [mm] measured with a "
                             "caliper from the 0 to the 100 tick of the printed x and y rulers")
        print(scale_report(args.ruler_x, args.ruler_y, square=args.square))
        return 0
    if args.ruler_x is not None or args.ruler_y is not None:
        raise ValueError("--ruler-x/--ruler-y go with --check")
    if args.square is None or args.output is None:
        raise ValueError("writing a board needs --square MM and -o FILE.pdf (or use --check)")
    # The board reads no file; its output may still not be a folder, and a disk error names it.
    check_output(args.output, what="board PDF")
    with writing(args.output, "board PDF"):
        lay = write_board_pdf(args.output, args.square, paper=args.paper, landscape=args.landscape,
                              margin=args.margin, title=not args.no_title)
    print(f"{args.output}: {lay.nx} x {lay.ny} squares of {lay.square:g} mm "
          f"(board {lay.width:g} x {lay.height:g} mm, {lay.inner_corners[0]} x {lay.inner_corners[1]} "
          f"inner corners) on {lay.paper_name}")
    print("print at 100 % (actual size, no fit-to-page), measure both 100 mm rulers with a caliper, then run:\n"
          f"  pkmcal board --check --square {lay.square:g} --ruler-x MEASURED_MM --ruler-y MEASURED_MM")
    return 0


def add_parser(sub) -> None:
    """Register ``pkmcal board`` on the subparsers of the main parser."""
    b = sub.add_parser(
        "board", help="write a printable chessboard PDF at true scale, or check a print's scale",
        description="Write a chessboard with two 100 mm check rulers as a true-scale vector PDF "
                    "(-o), or, with --check, turn the caliper readings of the printed rulers into the "
                    "per-axis print scale (printed / nominal; true square side = square * scale).")
    b.add_argument("--square", type=float, metavar="MM", help="square side [mm] (with --check: optional, "
                   "to print the true side per axis)")
    b.add_argument("--paper", type=str.upper, choices=["A4", "A3"], default="A4",
                   help="sheet size (default: A4)")
    b.add_argument("--landscape", action="store_true", help="landscape sheet (x along the long side)")
    b.add_argument("--margin", type=float, default=10.0, metavar="MM",
                   help="empty border on every side [mm] (default: 10)")
    b.add_argument("--no-title", action="store_true", help="leave out the caption")
    b.add_argument("-o", "--output", metavar="FILE", help="PDF to write, e.g. board.pdf")
    b.add_argument("--check", action="store_true",
                   help="compute the print scale from --ruler-x and --ruler-y instead of writing a board")
    b.add_argument("--ruler-x", type=float, metavar="MEASURED_MM", help="measured length of the x ruler [mm]")
    b.add_argument("--ruler-y", type=float, metavar="MEASURED_MM", help="measured length of the y ruler [mm]")
    b.set_defaults(func=_board)
