"""``pkmcal compare`` and ``pkmcal study``: the command lines of :mod:`pkmcal.studies.compare` and :mod:`pkmcal.studies.study`."""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from pkmcal.studies.compare import run_compare
from pkmcal.studies.evaluate import pooled
from pkmcal.studies.realmaps import FLOOR_REMOVED, floor_table, scheme_floor_summary
from pkmcal.studies.study import load_study, run_study

__all__ = ["add_parser"]


def _compare(args) -> int:
    maps = args.map
    res = run_compare(args.out, maps=maps, machine=args.machine, schemes=args.schemes, spacing=args.spacing,
                      evaluation=args.evaluation, quick=args.quick, measurement=args.measurement, cycles=args.cycles,
                      seed=args.seed, progress=args.progress, force=args.force, config=args.config,
                      resume=args.resume, floor=args.floor, residual_figures=args.residual_figures)
    print(f"results written to {res.out}/ (read summary.md first)")
    for rep in res.geometry or []:
        print(f"  {rep.source}: geometry determined by the map: {rep.chosen or 'none of the sets'} "
              f"(geometry.csv; summary.md says what one map cannot separate)")
    metric = "mean_abs"
    for f, why in res.skipped:
        print(f"  not a map, skipped: {f}: {why}")
    if res.resumed:
        print(f"  resumed: {len(res.resumed)} map(s) read back from {res.out}/maps/")
    if res.per_map is not None and len(res.per_map) > 1:
        _print_maps(res)
        return 0
    for _, r in res.best.iterrows():
        where = f"{r['source']} " if "source" in r and isinstance(r.get("source"), str) else ""
        extra = f" ({r['ratio_to_oracle']:.2f} x the oracle)" if "ratio_to_oracle" in r else ""
        runner = (f"; runner-up {r['runner_up']} {r[f'runner_up_{metric}']:.4f} mm"
                  if r.get("runner_up") else "")
        print(f"  {where}{r['direction']}: best {r['scheme']}  mean abs {r[metric]:.4f} mm{extra}{runner}")
    return 0


def _print_maps(res) -> None:
    """The median over the maps per scheme, beside the noise floor when there is one."""
    head = pooled(res.table)
    med = head.groupby("scheme")["mean_abs"].agg(["median", "count"]).sort_values("median")
    ratio = {}
    if res.floor and res.floor.get("machines"):
        for m, v in res.floor["machines"].items():
            print(f"  noise floor {m}: sigma {v['sigma_mm']:.4f} mm -> mean abs floor {v['floor_mean_abs_mm']:.4f} mm "
                  f"({' / '.join(v['pair'])}; {FLOOR_REMOVED} removed)")
        ratio = floor_table(res.table, res.floor).set_index("scheme")["median_ratio"].to_dict()
    with_floor = int(res.per_map["floor_mean_abs_mm"].notna().sum())
    print(f"  median mean abs over {len(res.per_map)} maps ({res.table['evaluation'].iloc[0]})"
          + (f"; median ratio to the floor over the {with_floor} maps that have one:" if ratio else ":"))
    own = {}
    if res.scheme_floors is not None and len(res.scheme_floors):
        own = scheme_floor_summary(res.scheme_floors).set_index("scheme")["worst_machine_median_ratio"].to_dict()
    for scheme, r in med.iterrows():
        extra = f"  {ratio[scheme]:.2f} x the floor" if scheme in ratio else ""
        if scheme in own and np.isfinite(own[scheme]):
            extra += f", {own[scheme]:.2f} x its own floor (worst machine)"
        print(f"    {scheme:<14} {r['median']:.4f} mm  ({int(r['count'])} maps){extra}")
    if own:
        print("  own floor: the probe's noise, the fitted points' noise carried into the prediction and the "
              "probing-direction term (summary.md, scheme_floors.csv)")


def _study(args) -> int:
    study = load_study(args.file)
    executor = None
    if args.workers is not None:
        if args.workers < 1:
            raise ValueError(f"--workers must be at least 1, got {args.workers}")
        executor = ProcessPoolExecutor(max_workers=args.workers)
    try:
        table = run_study(study, args.out, executor=executor, resume=args.resume, progress=not args.no_progress,
                          force=args.force)
    finally:
        if executor is not None:
            executor.shutdown()
    n = table["task_id"].nunique() if len(table) else 0
    print(f"{n} task(s) finished; table in {Path(args.out) / 'results.csv'} ({len(table)} rows)")
    return 0


def add_parser(sub) -> None:
    """Add the ``compare`` and ``study`` sub-commands to the ``pkmcal`` parser's subparsers."""
    c = sub.add_parser(
        "compare", help="compare fitting schemes on a measured map or a simulated machine",
        description="Score fitting schemes on measured deviation maps (--map: a firmware height map, a folder "
                    "of them or a glob, a session folder, an error-map CSV, a bundled real map name, or 'real' "
                    "for all of them): every scheme is fitted on the same centred coarse sub-grid and scored on "
                    "the same held-out measured points inside its hull (the rim apart), with the noise floor of "
                    "repeat maps of one machine beside the table; or calibrate a simulated machine at several "
                    "spacings and verify every scheme against its truth (--machine). Writes results.csv, "
                    "per_map.csv, summary.md and figures to --out.")
    src = c.add_mutually_exclusive_group(required=True)
    src.add_argument("--map", action="append", metavar="FILE_OR_NAME",
                     help="map to evaluate (repeatable): RRF heightmap.csv, Klipper printer.cfg, a folder of them "
                          "(its .cfg, .csv and .txt files; files that are not maps are listed and skipped), a "
                          "quoted glob such as 'maps/*.cfg', session folder, error-map CSV, bundled real map name, "
                          "or 'real'")
    src.add_argument("--machine", metavar="FILE_OR_PRESET", help="simulated machine: preset name or machine TOML")
    c.add_argument("--config", action="append", metavar="FILE",
                   help="--map: the printer's configuration, for the schemes 'model' and 'hybrid' (added to the "
                        "defaults): RRF config.g (repeat for config-override.g, which overrides it) or Klipper "
                        "printer.cfg (its SAVE_CONFIG block included). The map's geometry is identified too "
                        "(geometry.csv, summary.md). One z map determines the endstops' differences, the delta "
                        "radius, the tower angles' differences and a common rod length, which trades off with the "
                        "radius; not the mean endstop (the z datum), one rod's own length, tower tilts or carriage "
                        "scales (docs/printer_config.md)")
    c.add_argument("--schemes", help="comma-separated scheme names (default: every registered scheme that applies)")
    c.add_argument("--spacing", type=float, metavar="MM",
                   help="--map: coarse sub-grid spacing for --evaluation held-out (default twice the map's); "
                        "--machine: main calibration spacing (default 10, --quick 20)")
    c.add_argument("--evaluation", choices=["held-out", "kfold", "loo"], default="held-out",
                   help="how measured maps are scored: held-out (default, the headline: fit on the centred coarse "
                        "sub-grid, score the same measured points inside its hull for every scheme; the rim "
                        "outside is reported apart); kfold or loo measure the fill of a missing node instead")
    c.add_argument("--measurement", choices=["direct", "procedure"], default="direct",
                   help="--machine: x-y by the direct measurement model (default; fast) or the image procedure")
    c.add_argument("--cycles", type=int, help="--machine: measurement cycles (default 2, --quick 1)")
    c.add_argument("--seed", type=int, help="noise seed (default: the machine's) / k-fold seed (default 0)")
    c.add_argument("--quick", action="store_true", help="coarse settings that run in seconds")
    c.add_argument("--out", required=True, help="results folder")
    c.add_argument("--force", action="store_true",
                   help="write into --out even if another command (demo, ...) made it, or it is not empty")
    c.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True,
                   help="progress bars (a bar over the maps of a folder; default on)")
    c.add_argument("--resume", action="store_true",
                   help="--map: keep the maps an earlier run in --out finished (written one by one to "
                        "--out/maps/ as they finish) and score only the others; the settings must be the same")
    c.add_argument("--floor", action=argparse.BooleanOptionalAction, default=True,
                   help="--map: estimate the probe's noise floor from repeat maps of one machine (bundled maps by "
                        "their printer, other maps by their folder) and print each scheme's ratio to it, and (held-out) "
                        "to its own floor: that noise carried through the scheme's fit plus the probing-direction "
                        "term, by simulation (scheme_floors.csv; 3.8 s for the 7 bundled maps with a floor, "
                        "measured on a 2-core machine at load 1)")
    c.add_argument("--residual-figures", type=int, default=2, metavar="N",
                   help="--map: draw the residual figure of the first N maps (default 2; one took 60-120 s on a "
                        "shared 2-core machine at load 12)")
    c.set_defaults(func=_compare)

    s = sub.add_parser(
        "study", help="run a Monte Carlo study of schemes over a population of simulated machines",
        description="Run the study file (TOML: base machine, distributions of its error terms, schemes, "
                    "spacings, protocol) on a local process pool and collect results.csv in --out; --resume "
                    "continues an interrupted study.")
    s.add_argument("file", help="study file (TOML), e.g. examples/studies/bump_amplitude.toml")
    s.add_argument("--out", required=True, help="results folder")
    s.add_argument("--workers", type=int, help="processes (default 2)")
    s.add_argument("--resume", action="store_true", help="continue the study in --out")
    s.add_argument("--force", action="store_true",
                   help="write into --out even if another command (demo, compare) made it, or it is not empty")
    s.add_argument("--no-progress", action="store_true", help="no progress bars")
    s.set_defaults(func=_study)
