"""Tests of pkmcal.export.table2: Table II in the paper's layout, beside the paper, as Markdown, LaTeX and CSV."""

import pandas as pd
import pytest

from pkmcal.errormap import table2_frame
from pkmcal.export.table2 import (PAPER_TABLE2_FULL, ROW_TITLES, SETUP_TITLES, after_scheme, comparison_layout,
                                  paper_layout, to_latex, to_markdown, write_table2)


@pytest.fixture
def table():
    def row(setup, d, stage, scheme, mean, mx):
        return dict(setup=setup, direction=d, stage=stage, scheme=scheme, mean_abs=mean, max_abs=mx, points=10)
    return table2_frame([
        row("indicator", "z", "before", "none", 0.75, 2.05),
        row("indicator", "z", "after", "cubic", 0.0035, 0.02),
        row("indicator", "z", "after", "bicubic", 0.0025, 0.012),
        row("indicator", "z", "after", "oracle", 0.0020, 0.010),
        row("camera_laser", "x", "before", "none", 0.72, 2.7),
        row("camera_laser", "y", "before", "none", 0.71, 2.6),
        row("camera_laser", "x", "after", "cubic", 0.056, 0.45),
        row("camera_laser", "y", "after", "cubic", 0.051, 0.57),
        row("camera_laser", "x", "after", "bilinear", 0.0216, 0.062),
        row("camera_laser", "y", "after", "bilinear", 0.0125, 0.066),
        row("engraving", "x", "before", "none", 0.70, 2.1),
        row("engraving", "y", "before", "none", 0.60, 2.05),
        row("engraving", "x", "after", "bilinear", 0.025, 0.08),
        row("engraving", "y", "after", "bilinear", 0.015, 0.07),
    ])


def test_after_scheme_is_best_non_oracle(table):
    assert after_scheme(table, "indicator") == "bicubic"
    assert after_scheme(table, "camera_laser") == "bilinear"
    assert after_scheme(table, "engraving") == "bilinear"
    assert after_scheme(table[table["stage"] == "before"], "engraving") is None


def test_paper_layout_cells(table):
    lay = paper_layout(table)
    assert list(lay.index) == list(ROW_TITLES.values())
    assert list(lay.columns) == list(SETUP_TITLES.values())
    z = lay[SETUP_TITLES["indicator"]]
    assert z.tolist() == ["0.750", "2.050", "0.0025", "0.012"]
    xy = lay[SETUP_TITLES["camera_laser"]]
    assert xy.iloc[0] == "(0.720, 0.710)" and xy.iloc[2] == "(0.022, 0.013)"
    assert lay.attrs["schemes"] == {"indicator": "bicubic", "camera_laser": "bilinear", "engraving": "bilinear"}
    # a chosen scheme overrides the best one
    assert paper_layout(table, schemes={"camera_laser": "cubic"})[SETUP_TITLES["camera_laser"]].iloc[2] == \
        "(0.056, 0.051)"


def test_missing_setup_gives_empty_cells(table):
    lay = paper_layout(table[table["setup"] != "engraving"])
    assert lay[SETUP_TITLES["engraving"]].tolist() == ["", "", "", ""]


def test_comparison_layout_has_the_paper_numbers(table):
    comp = comparison_layout(table)
    paper = comp[SETUP_TITLES["engraving"] + " paper"].tolist()
    x, y = PAPER_TABLE2_FULL[("engraving", "x", "after")], PAPER_TABLE2_FULL[("engraving", "y", "after")]
    assert paper[2] == f"({x[0]:.3f}, {y[0]:.3f})" == "(0.143, 0.276)"
    assert comp[SETUP_TITLES["indicator"] + " paper"].tolist() == ["0.778", "2.008", "0.005", "0.059"]


def test_markdown_and_latex(table):
    md = to_markdown(comparison_layout(table))
    lines = md.strip().splitlines()
    assert len(lines) == 2 + 4 and all(line.count("|") == 8 for line in lines)
    tex = to_latex(paper_layout(table))
    assert r"\begin{tabular}{lccc}" in tex and r"$\Delta z^d$" in tex and r"(\Delta x_v^d, \Delta y_v^d)" in tex
    assert tex.count(r"\\") == 5 and r"\toprule" in tex and r"\bottomrule" in tex
    assert "(0.720, 0.710)" in tex


def test_latex_escapes_user_text():
    df = pd.DataFrame({"a_b & 50%": ["x_1"]}, index=["row #1"])
    tex = to_latex(df)
    assert r"a\_b \& 50\%" in tex and r"x\_1" in tex and r"row \#1" in tex


def test_write_table2(tmp_path, table):
    paths = write_table2(table, tmp_path / "out")
    assert sorted(p.name for p in paths) == ["table2.csv", "table2.md", "table2.tex", "table2_paper_layout.csv"]
    back = pd.read_csv(tmp_path / "out" / "table2.csv")
    assert len(back) == len(table) and set(back["setup"]) == {"indicator", "camera_laser", "engraving"}
    assert "(0.143, 0.276)" in (tmp_path / "out" / "table2.md").read_text()


def test_bad_table_names_the_missing_columns():
    with pytest.raises(ValueError, match="missing.*setup"):
        paper_layout(pd.DataFrame({"direction": ["z"], "stage": ["before"], "scheme": ["none"],
                                   "mean_abs": [1.0], "max_abs": [2.0]}))
