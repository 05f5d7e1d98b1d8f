"""``pkmcal demo --heights``: the volumetric demo end to end on a tiny grid, and its refusals."""

import pytest

import pkmcal.cli.demo as demo_cli
from pkmcal.cli.main import main
from pkmcal.studies.volumetric import run_volumetric_demo
from pkmcal.volumetric import load_compensation, load_volumetric


def test_volumetric_demo_writes_its_folder(tmp_path):
    out = tmp_path / "vol"
    res = run_volumetric_demo(out, heights=(0.0, 100.0), protocol="quick", spacing=40.0,
                              schemes=("blend-linear",), progress=False)
    names = {p.name for p in out.iterdir()}
    assert {"summary.md", "table2_heights.csv", "table2_heights.md", "lean.csv", "figure_error_vs_height.png",
            "compensation_blend-linear.json", "compensation_single-plane.json", "sessions"} <= names
    comp = load_volumetric(out / "compensation_blend-linear.json")
    assert comp.heights == [0.0, 100.0]
    assert type(load_compensation(out / "compensation_single-plane.json")).__name__ == "Compensation"
    t = res.table2
    after = t[(t["stage"] == "after")].set_index(["scheme", "direction", "height"])["mean_abs"]
    # The single plane holds at its plane only; the volumetric scheme holds at the top plane too.
    assert after[("single-plane", "x", 100.0)] > 5 * after[("blend-linear", "x", 100.0)]
    assert after[("blend-linear", "x", 100.0)] < 0.06
    # the camera-laser image verification on the plane half-way
    assert ("blend-linear (camera-laser images)", "x", 50.0) in after.index
    assert "## The lean" in (out / "summary.md").read_text()
    with pytest.raises(FileExistsError, match="--resume"):
        run_volumetric_demo(out, heights=(0.0, 100.0), protocol="quick", spacing=40.0, progress=False)


@pytest.mark.parametrize("heights, words", [("0", "two or more planes"), ("0,5", "12 mm thick"),
                                            ("0,abc", "'abc' is not a number"), ("0,400", "z range")])
def test_bad_heights_are_refused_naming_the_option(tmp_path, capsys, heights, words):
    assert main(["demo", "--heights", heights, "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert words in err
    assert not (tmp_path / "o" / "sessions").exists()


@pytest.mark.parametrize("argv, words", [
    (["--heights", "0,100,200", "--schemes", "carriage,spline9"], "--schemes: spline9; choose among"),
    (["--heights", "0,100,200", "--schemes", ","], "--schemes: no scheme given"),
    (["--schemes", "carriage"], "give --heights too"),
    (["--heights", "0,200", "--schemes", "carriage,carriage-ml"], "--schemes: carriage-ml needs three planes"),
    (["--heights", "0,200", "--schemes", "carriage-cv,carriage-ml"], "carriage-cv, carriage-ml need three")])
def test_bad_schemes_are_refused_naming_the_option(tmp_path, capsys, argv, words):
    assert main(["demo", *argv, "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    assert words in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_schemes_option_reaches_the_volumetric_demo(tmp_path, monkeypatch):
    seen = {}

    def fake(out, **kw):
        seen.update(kw)
        raise RuntimeError("stop here: only the options are checked")

    monkeypatch.setattr(demo_cli, "run_volumetric_demo", fake)
    assert main(["demo", "--heights", "0,100,200", "--schemes", "carriage, carriage-cv,carriage-ml", "--out",
                 str(tmp_path / "o"), "--no-progress"]) == 2
    assert seen["schemes"] == ("carriage", "carriage-cv", "carriage-ml")
    assert seen["heights"] == [0.0, 100.0, 200.0]
