"""The demo: calibrate a simulated machine in z end to end and write a results folder.

``pkmcal demo --out DIR`` calls :func:`run_demo`. The folder holds:

- ``summary.md``: read this first (Table II beside the paper's, times, figures);
- ``table2.csv``: Table II as a tidy table (direction, stage, scheme, mean_abs, max_abs, points);
- ``figure_6_z.pdf|png``, ``figure_7_z.pdf|png``: the z panels of Figures 6 and 7;
- ``compensation_<scheme>.json``: the fitted compensations, usable with ``Compensation.load``;
- ``sessions/``: the raw sessions (calibration scan and one verification run per scheme).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .calibration import fit_map, load_z_map, region_of, table2_rows, verify_z
from .compensation import Compensation
from .drivers.sim import open_sim_rig
from .errormap import table2_frame
from .plots import figure_6, figure_7, publication_style, save_figure
from .procedures import ZScanSettings, run_z_scan
from .sim.oracle import OracleCompensation
from .workspace import CircularGrid

__all__ = ["PROTOCOLS", "DEFAULT_SCHEMES", "PAPER_TABLE2", "run_demo", "DemoResult"]

PROTOCOLS = {
    # coarse grid, one cycle: CI and a first look (well under a minute)
    "quick": {"spacing": 20.0, "cycles": 1, "directions": "alternate", "verify_spacing": 10.0, "datum_touches": 5},
    # a few minutes: 10 mm grid, forward + reverse, verified on 5 mm
    "default": {"spacing": 10.0, "cycles": 2, "directions": "alternate", "verify_spacing": 5.0, "datum_touches": 10},
    # the paper's: 5 mm grid (2053 points), 3 forward + 3 reverse cycles, verified on 2.5 mm (8161 points)
    "paper": {"spacing": 5.0, "cycles": 6, "directions": "blocks", "verify_spacing": 2.5, "datum_touches": 10},
}
DEFAULT_SCHEMES = ("cubic", "bicubic", "bilinear")

# The paper's Table II, digital indicator column [mm], and Table I's z time per cycle.
PAPER_TABLE2 = {("z", "before"): (0.778, 2.008), ("z", "after"): (0.005, 0.059)}
PAPER_Z_CYCLE_MIN = 61.0


@dataclass
class DemoResult:
    """What :func:`run_demo` produced."""

    out: Path
    table2: pd.DataFrame
    files: list[Path] = field(default_factory=list)
    timings: dict = field(default_factory=dict)


def run_demo(out, *, machine="paper_like", protocol: str = "default", spacing: float | None = None,
             cycles: int | None = None, schemes=DEFAULT_SCHEMES, seed: int | None = None,
             resume: bool = False, progress: bool = True) -> DemoResult:
    """Calibrate a simulated machine in z and verify it; write the results folder.

    Parameters
    ----------
    out : path
        Results folder (created). A folder holding an earlier run is refused
        unless ``resume=True``, which continues its sessions.
    machine : str or MachineSpec
        Preset name or TOML file.
    protocol : {"quick", "default", "paper"}
    spacing, cycles : optional overrides of the protocol's calibration grid
        spacing [mm] and cycle count; the verification grid is half the spacing.
    schemes : sequence of str
        Fitting schemes to compare (each is verified on its own run), plus the oracle.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; choose one of {', '.join(PROTOCOLS)}")
    p = dict(PROTOCOLS[protocol])
    if spacing is not None:
        if not spacing > 0:
            raise ValueError(f"--spacing must be a positive number of mm, got {spacing}")
        p["spacing"], p["verify_spacing"] = float(spacing), float(spacing) / 2
    if cycles is not None:
        if int(cycles) != cycles or cycles < 1:
            raise ValueError(f"--cycles must be a whole number >= 1, got {cycles}")
        p["cycles"] = int(cycles)
    out = Path(out)
    if (out / "sessions").exists() and not resume:
        raise FileExistsError(f"results folder '{out}' already holds a demo run; choose another --out, "
                              "or pass --resume to continue it")
    t0 = time.perf_counter()
    rig = open_sim_rig(machine, seed=seed)
    spec = rig.world.spec
    settings = ZScanSettings(datum_touches=p["datum_touches"])
    grid = CircularGrid(spec.workspace_radius, p["spacing"])
    fine = CircularGrid(spec.workspace_radius, p["verify_spacing"])
    sessions = out / "sessions"
    z_path = sessions / "z"
    run_z_scan(rig, z_path, grid, cycles=p["cycles"], directions=p["directions"], settings=settings,
               resume=resume, progress=progress)
    emap = load_z_map(z_path)
    t_scan = time.perf_counter()

    rows = [table2_rows(emap, "before", "none")]
    files: list[Path] = []
    comps: dict[str, object] = {}
    fitted_at_grid = {}
    for name in schemes:
        fitter = fit_map(emap, name)
        comp = Compensation(z=fitter, region=region_of(emap), meta={"z_scheme": name, "z_session": str(z_path)})
        comp.save(out / f"compensation_{name}.json")
        files.append(out / f"compensation_{name}.json")
        comps[name] = comp
        fitted_at_grid[name] = fitter.predict(emap.points[:, :2])
    comps["oracle"] = OracleCompensation(rig.world)
    t_fit = time.perf_counter()

    after = {}
    for name, comp in comps.items():
        after[name] = verify_z(rig, comp, fine, sessions / f"verify_{name}", settings=settings, resume=resume,
                               progress=progress)
        rows.append(table2_rows(after[name], "after", name))
    t_verify = time.perf_counter()

    table = table2_frame(rows)
    oracle_mean = float(table.query("stage == 'after' and scheme == 'oracle'")["mean_abs"].iloc[0])
    table["ratio_to_oracle"] = np.where(table["stage"] == "after", table["mean_abs"] / oracle_mean, np.nan)
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "table2.csv", index=False, float_format="%.6f")
    files.append(out / "table2.csv")

    ok = emap.usable
    with publication_style():
        fig6 = figure_6(emap.points[ok, :2], {"z": emap.deviation[ok]},
                        {"z": fitted_at_grid.get("cubic", next(iter(fitted_at_grid.values())))[ok]})
        files += save_figure(fig6, out / "figure_6_z")
        shown = "cubic" if "cubic" in after else next(iter(after))
        a = after[shown]
        fig7 = figure_7(a.points[a.usable, :2], {"z": a.deviation[a.usable]})
        files += save_figure(fig7, out / "figure_7_z")
    t_end = time.perf_counter()

    timings = {"wall_scan_s": t_scan - t0, "wall_fit_s": t_fit - t_scan, "wall_verify_s": t_verify - t_fit,
               "wall_figures_s": t_end - t_verify, "wall_total_s": t_end - t0,
               "sim_z_scan_s": float(emap.meta.get("measurement_time_s") or 0.0),
               "sim_verify_s": float(after[next(iter(after))].meta.get("measurement_time_s") or 0.0)}
    summary = _summary(spec, protocol, p, grid, fine, table, timings, best=_best(table))
    (out / "summary.md").write_text(summary, encoding="utf-8")
    files.append(out / "summary.md")
    rig.close()
    return DemoResult(out=out, table2=table, files=files, timings=timings)


def _best(table: pd.DataFrame) -> str:
    after = table[(table["stage"] == "after") & (table["scheme"] != "oracle")]
    return str(after.sort_values("mean_abs")["scheme"].iloc[0])


def _md_table(df: pd.DataFrame) -> str:
    cols = list(df.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in df.iterrows():
        cells = []
        for c in cols:
            v = r[c]
            cells.append("" if isinstance(v, float) and np.isnan(v) else
                         f"{v:.4f}" if isinstance(v, float) else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _summary(spec, protocol, p, grid, fine, table, timings, best) -> str:
    before = table[table["stage"] == "before"].iloc[0]
    best_row = table[(table["stage"] == "after") & (table["scheme"] == best)].iloc[0]
    per_cycle_min = timings["sim_z_scan_s"] / p["cycles"] / 60.0
    scale = 2053 / grid.size
    paper_rows = []
    for (_, stage), (mean, mx) in PAPER_TABLE2.items():
        paper_rows.append(f"| paper, {stage} calibration | {mean:.3f} | {mx:.3f} |")
    ours = [f"| pkmcal, before calibration | {before.mean_abs:.3f} | {before.max_abs:.3f} |"]
    for _, r in table[table["stage"] == "after"].iterrows():
        ours.append(f"| pkmcal, after ({r.scheme}) | {r.mean_abs:.4f} | {r.max_abs:.4f} |")
    return f"""# pkmcal demo: z calibration of the simulated machine `{spec.name}`

{spec.description}

Protocol `{protocol}`: calibration grid {p['spacing']} mm ({grid.size} points, radius {grid.radius} mm),
{p['cycles']} cycle(s) ({p['directions']}); verification on a {p['verify_spacing']} mm grid ({fine.size} points),
one run per scheme. The `oracle` inverts the simulator's true error exactly: its row is the noise floor.

## Result

Mean absolute z deviation **{before.mean_abs:.3f} mm before** calibration, **{best_row.mean_abs:.4f} mm after**
with the best scheme (`{best}`, {best_row.ratio_to_oracle:.2f} x the oracle).

## Table II (digital indicator column) [mm]

| | mean abs. Δz^d | max abs. Δz^d |
|---|---|---|
{chr(10).join(paper_rows)}
{chr(10).join(ours)}

Tidy form (`table2.csv`):

{_md_table(table)}

## Times

- Simulated measurement time of the z scan: {timings['sim_z_scan_s'] / 60:.1f} min in all,
  {per_cycle_min:.1f} min per cycle of {grid.size} points (about {per_cycle_min * scale:.0f} min for the
  paper's 2053 points; the paper's Table I: {PAPER_Z_CYCLE_MIN:.0f} min).
- Wall time of this run: {timings['wall_total_s']:.1f} s (scan {timings['wall_scan_s']:.1f} s, fits
  {timings['wall_fit_s']:.2f} s, verification {timings['wall_verify_s']:.1f} s, figures {timings['wall_figures_s']:.1f} s).

## Figures

Figure 6 (z): deviation before calibration and the fitted cubic.

![Figure 6, z](figure_6_z.png)

Figure 7 (z): deviation after calibration with the cubic.

![Figure 7, z](figure_7_z.png)

Files: `table2.csv`, `figure_6_z.pdf`, `figure_7_z.pdf`, `compensation_<scheme>.json`, raw sessions in `sessions/`.
"""
