"""The ``pkmcal`` command line."""

from __future__ import annotations

import argparse
import sys

__all__ = ["main"]


def _demo(args) -> int:
    from .demo import run_demo

    protocol = "paper" if args.paper else "quick" if args.quick else "default"
    result = run_demo(args.out, machine=args.machine, protocol=protocol, spacing=args.spacing,
                      cycles=args.cycles, seed=args.seed, resume=args.resume, progress=not args.no_progress)
    print(f"results written to {result.out}/ (read summary.md first)")
    t = result.table2
    for _, r in t.iterrows():
        print(f"  {r.direction}  {r.stage:6s}  {r.scheme:9s}  mean {r.mean_abs:.4f} mm  max {r.max_abs:.4f} mm"
              f"  ({r.points} points)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="pkmcal", description="Modeless calibration of linear-delta machines.")
    sub = ap.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="calibrate the simulated machine in z end to end and write a results folder")
    d.add_argument("--out", default="pkmcal-demo", help="results folder (default: ./pkmcal-demo)")
    d.add_argument("--machine", default="paper_like", help="preset name or machine TOML file (default: paper_like)")
    g = d.add_mutually_exclusive_group()
    g.add_argument("--paper", action="store_true", help="the paper's protocol: 5 mm grid, 6 cycles, 2.5 mm verification")
    g.add_argument("--quick", action="store_true", help="coarse grid, one cycle: well under a minute")
    d.add_argument("--spacing", type=float, help="calibration grid spacing [mm] (verification: half of it)")
    d.add_argument("--cycles", type=int, help="number of measurement cycles")
    d.add_argument("--seed", type=int, help="noise seed (default: the machine's)")
    d.add_argument("--resume", action="store_true", help="continue the sessions of an interrupted run in --out")
    d.add_argument("--no-progress", action="store_true", help="no progress bars")
    d.set_defaults(func=_demo)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("interrupted; the sessions on disk are consistent: run again with --resume", file=sys.stderr)
        return 130
    except (ValueError, FileExistsError, FileNotFoundError, RuntimeError) as exc:
        print(f"pkmcal {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
