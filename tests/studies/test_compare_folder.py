"""``pkmcal compare --map DIR`` / globs: a folder of firmware maps, --resume, per_map.csv, the noise floor."""

import json
import math

import numpy as np
import pandas as pd
import pytest

from pkmcal.cli import main
from pkmcal.studies.compare import load_maps, map_sources, run_compare
from pkmcal.studies.realmaps import floor_table, noise_floor

SCHEMES = "cubic,bilinear,mesh_klipper"
RADIUS, N = 125.0, 11          # Klipper: 11 x 11 at 25 mm, 81 probed nodes


def _surface(x, y):
    return 0.05 * np.sin(x / 40.0) * np.cos(y / 55.0) + 1e-4 * x


def _klipper(path, z_of, profile="default"):
    step = math.floor(2 * RADIUS / (N - 1) * 100) / 100
    c = np.arange(N) * step - (N // 2) * step
    gx, gy = np.meshgrid(c, c)
    z = z_of(gx, gy)
    probed = np.hypot(gx, gy) <= RADIUS
    for j in range(N):          # Klipper's padding: the row's end values copied outwards
        k = np.flatnonzero(probed[j])
        z[j, :k[0]] = z[j, k[0]]
        z[j, k[-1] + 1:] = z[j, k[-1]]
    rows = "\n".join("#*# \t" + ", ".join(f"{v:.6f}" for v in r) for r in z)
    path.write_text(f"[bed_mesh]\nmesh_radius: {RADIUS:g}\nmesh_origin: 0,0\nround_probe_count: {N}\n\n"
                    f"#*# [bed_mesh {profile}]\n#*# version = 1\n#*# points =\n{rows}\n#*# x_count = {N}\n"
                    f"#*# y_count = {N}\n#*# mesh_x_pps = 2\n#*# mesh_y_pps = 2\n#*# algo = lagrange\n"
                    f"#*# tension = 0.2\n#*# min_x = {c[0]}\n#*# max_x = {c[-1]}\n#*# min_y = {c[0]}\n"
                    f"#*# max_y = {c[-1]}\n")
    return path


def _folder(tmp_path, n=3, noise=0.003, seed=0):
    """n repeat maps of one machine: the same surface, another tilt, height and bowl each, probe noise."""
    rng = np.random.default_rng(seed)
    folder = tmp_path / "maps"
    folder.mkdir()
    for i in range(n):
        a, b, c, d = rng.normal(0, [0.05, 2e-4, 2e-4, 2e-6])
        _klipper(folder / f"m{i}.cfg",
                 lambda x, y: _surface(x, y) + a + b * x + c * y + d * (x * x + y * y) + rng.normal(0, noise, x.shape))
    (folder / "printer.cfg").write_text("[printer]\nkinematics: delta\n")   # a config without a mesh
    (folder / "notes.md").write_text("not read: not a map suffix\n")
    return folder


def test_the_noise_floor_recovers_the_probe_noise(tmp_path):
    # ground truth: 4 maps of one surface, each re-levelled (plane) and re-calibrated (bowl), noise 3 um
    folder = _folder(tmp_path, n=4, noise=0.003)
    maps = load_maps(folder, skipped := [])
    assert [n for n, _ in maps] == ["m0", "m1", "m2", "m3"] and len(skipped) == 1
    floor = noise_floor(maps)
    (mach,) = floor["machines"].values()
    assert len(floor["pairs"]) == 6 and all(p["n"] == 81 for p in floor["pairs"])
    assert 0.0025 < mach["sigma_mm"] < 0.0033                     # the tightest of 6 pairs, each ~3 um
    for p in floor["pairs"]:                                     # every pair near the truth after plane + bowl
        assert p["sigma_mm"] == pytest.approx(0.003, rel=0.25)
        assert p["sigma_plane_mm"] >= p["sigma_mm"] - 1e-12      # the plane alone leaves the bowl in
    assert mach["floor_mean_abs_mm"] == pytest.approx(mach["sigma_mm"] * math.sqrt(2 / math.pi))
    # maps of another folder are another machine: no pair across folders
    other = tmp_path / "other"
    other.mkdir()
    _klipper(other / "x.cfg", _surface)
    assert len(noise_floor(maps + load_maps(other))["pairs"]) == 6


def test_compare_a_folder_resume_and_the_per_map_table(tmp_path, capsys):
    folder = _folder(tmp_path)
    assert [p.name for p in map_sources(folder)] == ["m0.cfg", "m1.cfg", "m2.cfg", "printer.cfg"]
    assert [p.name for p in map_sources(str(folder / "m*.cfg"))] == ["m0.cfg", "m1.cfg", "m2.cfg"]
    with pytest.raises(FileNotFoundError, match="matches no file"):
        map_sources(str(folder / "z*.cfg"))
    out = tmp_path / "cmp"
    r = run_compare(out, maps=folder, schemes=SCHEMES, residual_figures=0)
    assert [f.endswith("printer.cfg") for f, _ in r.skipped] == [True] and "bed_mesh NAME" in r.skipped[0][1]
    per = pd.read_csv(out / "per_map.csv")
    assert per["source"].tolist() == ["m0", "m1", "m2"]
    assert (per["padding"] == "mesh_radius").all() and (per["n_measured"] == 81).all()
    assert (per["n_train"] + per["n_test"] + per["n_rim"] == 81).all()
    assert np.isfinite(per["floor_mean_abs_mm"]).all()
    np.testing.assert_allclose(per["ratio_cubic"], per["mean_abs_cubic"] / per["floor_mean_abs_mm"], rtol=1e-5)
    ft = floor_table(r.table, r.floor).set_index("scheme")
    assert ft.loc["cubic", "median_ratio"] == pytest.approx(per["ratio_cubic"].median(), rel=1e-5)
    summary = (out / "summary.md").read_text()
    assert "## Noise floor of the maps" in summary and "## Rim extrapolation (not in the headline)" in summary
    assert "printer.cfg" in summary
    # each scheme beside its own floor (probe noise carried through the fit, probing-direction term)
    own = pd.read_csv(out / "scheme_floors.csv")
    assert sorted(own["source"].unique()) == ["m0", "m1", "m2"] and (own["floor_mean_abs_mm"] > 0).all()
    assert len(r.scheme_floors) == len(own) and "### Each scheme beside its own floor" in summary
    files = sorted(p.name for p in (out / "maps").iterdir())
    assert files == ["m0_z.json", "m1_z.json", "m2_z.json"]
    first = pd.read_csv(out / "results.csv")

    # a second run with --resume reads every map back: the same table
    again = run_compare(out, maps=folder, schemes=SCHEMES, resume=True, residual_figures=0)
    assert again.resumed == ["m0", "m1", "m2"]
    pd.testing.assert_frame_equal(pd.read_csv(out / "results.csv").drop(columns=["fit_s", "predict_s"]),
                                  first.drop(columns=["fit_s", "predict_s"]))
    # a changed map is scored again, the others are kept
    _klipper(folder / "m1.cfg", lambda x, y: _surface(x, y) + 0.01)
    assert run_compare(out, maps=folder, schemes=SCHEMES, resume=True, residual_figures=0).resumed == ["m0", "m2"]
    # other settings are refused, naming them
    with pytest.raises(ValueError, match="other settings.*schemes"):
        run_compare(out, maps=folder, schemes="cubic", resume=True, residual_figures=0)

    # the CLI: a quoted glob, the median table and the floor printed
    capsys.readouterr()
    assert main(["compare", "--map", str(folder / "m*.cfg"), "--schemes", SCHEMES, "--out", str(out),
                 "--no-progress", "--resume", "--residual-figures", "0"]) == 0
    printed = capsys.readouterr().out
    assert "noise floor folder" in printed and "x the floor" in printed and "median mean abs over 3 maps" in printed
    assert "x its own floor (worst machine)" in printed


def test_a_run_that_stops_keeps_the_maps_it_finished(tmp_path):
    folder = _folder(tmp_path)
    # the last map is too small to hold a sub-grid: the run stops there, after writing the first two
    (folder / "m2.cfg").write_text((folder / "m0.cfg").read_text())
    text = (folder / "m2.cfg").read_text().replace("mesh_radius: 125", "mesh_radius: 30")
    lines = [ln for ln in text.splitlines() if not ln.startswith("#*# \t")]
    step = 25.0
    z = "\n".join("#*# \t" + ", ".join(["0.010000", "0.020000", "0.015000"]) for _ in range(3))
    text = "\n".join(lines).replace("#*# points =", "#*# points =\n" + z)
    text = (text.replace(f"x_count = {N}", "x_count = 3").replace(f"y_count = {N}", "y_count = 3")
            .replace("round_probe_count: 11", "round_probe_count: 3"))
    for key in ("min_x", "min_y"):
        text = text.replace(f"{key} = -125.0", f"{key} = {-step}")
    for key in ("max_x", "max_y"):
        text = text.replace(f"{key} = 125.0", f"{key} = {step}")
    (folder / "m2.cfg").write_text(text)
    out = tmp_path / "cmp"
    with pytest.raises(ValueError, match="span an area|sub-grid"):
        run_compare(out, maps=folder, schemes=SCHEMES, residual_figures=0)
    assert sorted(p.name for p in (out / "maps").iterdir()) == ["m0_z.json", "m1_z.json"]
    doc = json.loads((out / "maps" / "m0_z.json").read_text())
    assert doc["source"] == "m0" and doc["settings"]["evaluation"] == "held-out"
    _klipper(folder / "m2.cfg", _surface)            # fixed: --resume scores only the map that was missing
    r = run_compare(out, maps=folder, schemes=SCHEMES, resume=True, residual_figures=0)
    assert r.resumed == ["m0", "m1"] and len(r.per_map) == 3
