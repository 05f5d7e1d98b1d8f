"""Tests of the ``pkmcal`` command line (in-process: pkmcal.cli.main)."""

import pandas as pd
import pytest

from pkmcal.cli import main

TABLE2 = ["setup", "direction", "stage", "scheme", "mean_abs", "max_abs", "points"]


@pytest.fixture(scope="module")
def quick_demo(tmp_path_factory):
    """One ``pkmcal demo --quick`` run, shared by the tests that read its folder."""
    out = tmp_path_factory.mktemp("cli") / "demo"
    code = main(["demo", "--quick", "--no-progress", "--out", str(out)])
    return code, out


def test_demo_quick_writes_the_results_folder(quick_demo, capsys):
    code, out = quick_demo
    assert code == 0
    for name in ("table2.csv", "table2.md", "table2.tex", "table2_paper_layout.csv", "summary.md",
                 *(f"figure_{k}.{ext}" for k in (6, 7, 8, 9) for ext in ("pdf", "png")),
                 "compensation_cubic.json", "camera_intrinsics.json", "engraving_uncompensated.gcode",
                 "engraving_compensated.gcode"):
        assert (out / name).is_file(), name
        assert (out / name).stat().st_size > 0, name
    assert (out / "figure_6.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "figure_9.pdf").read_bytes()[:5] == b"%PDF-"
    summary = (out / "summary.md").read_text(encoding="utf-8")
    assert "Table II" in summary and "paper_like" in summary and "Engraving verification" in summary
    assert "![figure_8](figure_8.png)" in summary
    assert r"\begin{tabular}" in (out / "table2.tex").read_text()
    comp = (out / "engraving_compensated.gcode").read_text()
    plain = (out / "engraving_uncompensated.gcode").read_text()
    assert comp != plain and "compensat" in comp.splitlines()[0].lower() + comp[:2000].lower()


def test_demo_table2_columns_and_rows(quick_demo):
    _, out = quick_demo
    t = pd.read_csv(out / "table2.csv")
    assert list(t.columns[:7]) == TABLE2
    rows = set(zip(t["stage"], t["scheme"]))
    for row in [("before", "none"), ("after", "cubic"), ("after", "bicubic"), ("after", "bilinear"),
                ("after", "oracle")]:
        assert row in rows, row
    assert set(t["direction"]) == {"x", "y", "z"}
    assert set(t["setup"]) == {"indicator", "camera_laser", "engraving"}
    assert (t["points"] > 0).all()
    for d in "xyz":
        td = t[(t["direction"] == d) & (t["setup"] != "engraving")]
        assert set(zip(td["stage"], td["scheme"])) >= {("before", "none"), ("after", "cubic"), ("after", "oracle")}
        before = td[(td["stage"] == "before")]["mean_abs"].iloc[0]
        after = td[(td["stage"] == "after")]
        assert before > 0.3
        assert (after["mean_abs"] < before / 5).all(), d
        assert (after["max_abs"] >= after["mean_abs"]).all()
        assert (td.loc[td["scheme"] == "oracle", "ratio_to_oracle"] == 1.0).all()


def test_demo_again_without_resume_exits_2_naming_the_folder(quick_demo, capsys):
    code, out = quick_demo
    assert code == 0
    capsys.readouterr()
    assert main(["demo", "--quick", "--no-progress", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(out) in err and "--resume" in err
    assert "Traceback" not in err


def test_demo_resume_with_another_spacing_exits_2(quick_demo, capsys):
    _, out = quick_demo
    capsys.readouterr()
    assert main(["demo", "--quick", "--no-progress", "--resume", "--spacing", "25", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "identity.grid.spacing" in err and str(out) in err


def test_demo_malformed_machine_exits_2_naming_file_and_field(tmp_path, capsys):
    bad = tmp_path / "machine.toml"
    bad.write_text("[nominal]\nrod_lenght = 350.0\n", encoding="utf-8")
    out = tmp_path / "out"
    assert main(["demo", "--quick", "--no-progress", "--machine", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "nominal.rod_lenght" in err and "rod_length" in err
    assert not (out / "sessions").exists()


def test_demo_wrong_type_in_machine_exits_2(tmp_path, capsys):
    bad = tmp_path / "machine.toml"
    bad.write_text("[indicator]\ntravel = \"long\"\n", encoding="utf-8")
    assert main(["demo", "--quick", "--no-progress", "--machine", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "indicator.travel" in err


def test_demo_missing_machine_file_exits_2(tmp_path, capsys):
    missing = tmp_path / "nope.toml"
    assert main(["demo", "--quick", "--no-progress", "--machine", str(missing), "--out", str(tmp_path / "o")]) == 2
    assert str(missing) in capsys.readouterr().err


@pytest.mark.parametrize("spacing", ["0", "-5"])
def test_demo_bad_spacing_exits_2(tmp_path, capsys, spacing):
    out = tmp_path / "out"
    assert main(["demo", "--quick", "--no-progress", "--spacing", spacing, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--spacing" in err and "positive" in err
    assert not out.exists()


def test_demo_bad_cycles_exits_2(tmp_path, capsys):
    assert main(["demo", "--quick", "--no-progress", "--cycles", "0", "--out", str(tmp_path / "o")]) == 2
    assert "--cycles" in capsys.readouterr().err


def test_unknown_command_and_conflicting_flags_are_usage_errors(capsys):
    with pytest.raises(SystemExit) as info:
        main(["nonsense"])
    assert info.value.code == 2
    with pytest.raises(SystemExit) as info:
        main(["demo", "--quick", "--paper"])
    assert info.value.code == 2


def test_demo_engraving_agrees_with_the_camera_laser_verification(quick_demo):
    """The second, independent instrument (engraved sheet, scanner) sees what the camera-laser sees."""
    _, out = quick_demo
    t = pd.read_csv(out / "table2.csv")
    eng = t[t["setup"] == "engraving"]
    assert set(zip(eng["direction"], eng["stage"])) == {("x", "before"), ("y", "before"), ("x", "after"),
                                                        ("y", "after")}
    scheme = eng[eng["stage"] == "after"]["scheme"].iloc[0]
    for d in "xy":
        e = eng[eng["direction"] == d].set_index("stage")["mean_abs"]
        cam = t[(t["setup"] == "camera_laser") & (t["direction"] == d)]
        c_before = cam[cam["stage"] == "before"]["mean_abs"].iloc[0]
        c_after = cam[(cam["stage"] == "after") & (cam["scheme"] == scheme)]["mean_abs"].iloc[0]
        assert e["before"] > 0.3 and abs(e["before"] - c_before) < 0.25, d
        assert e["after"] < e["before"] / 10 and abs(e["after"] - c_after) < 0.02, d


def test_demo_writes_the_z_compensation_its_xy_scan_ran_with(quick_demo):
    # pkmcal backlash --compensation checks the file against the hash the x-y session recorded
    # (README, "Backlash"): the demo's file must be that one, read back from disk.
    import json

    from pkmcal.compensation import Compensation
    from pkmcal.studies.demo import XY_SCAN_Z_COMPENSATION
    from pkmcal.workflow.backlash import _identity_hash

    _, out = quick_demo
    named = json.loads((out / "sessions" / "xy" / "metadata.json").read_text())["identity"]["compensation"]
    comp = Compensation.load(out / XY_SCAN_Z_COMPENSATION)
    assert named["name"] == "z:cubic"
    assert _identity_hash(comp) == named["sha256"]
