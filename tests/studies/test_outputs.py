"""Results folders (issue 12, item 3): each command marks its folder and refuses another command's."""

import json
from pathlib import Path

import numpy as np
import pytest

from pkmcal.cli import main
from pkmcal.common.outputs import MARKER, OutputFolderError, claim_output_folder, output_command
from pkmcal.errormap import ErrorMap
from pkmcal.studies.compare import run_compare
from pkmcal.studies.demo import run_demo
from pkmcal.workspace import CircularGrid

COMMANDS = ("demo", "compare", "study")
QUICK_STUDY = Path(__file__).resolve().parents[2] / "examples" / "studies" / "quick.toml"


def _bed_map(folder):
    g = CircularGrid(60.0, 10.0)
    p = g.points
    n = len(p)
    emap = ErrorMap("z", p, 0.05 * np.sin(p[:, 0] / 30) + 1e-3 * p[:, 1] / 60, np.zeros(n), np.ones(n, dtype=int),
                    np.zeros(n, dtype=int), np.full(n, "", dtype=object), {"grid": g.to_dict()})
    path = folder / "bed.csv"
    emap.save(path)
    return path


def _made_by(folder, owner):
    """A results folder as ``owner`` leaves it: marked, with a summary.md; None: an unmarked folder."""
    if owner is None:
        folder.mkdir(parents=True)
    else:
        claim_output_folder(folder, owner)
    (folder / "summary.md").write_text(f"# the results of {owner}\n")
    return (folder / "summary.md").read_bytes()


def _argv(command, out, extra=()):
    if command == "demo":
        return ["demo", "--quick", "--no-xy", "--no-engraving", "--no-progress", "--out", str(out), *extra]
    if command == "study":
        return ["study", str(QUICK_STUDY), "--workers", "1", "--no-progress", "--out", str(out), *extra]
    return ["compare", "--map", str(out.parent / "bed.csv"), "--schemes", "cubic", "--no-progress",
            "--out", str(out), *extra]


# ---------------------------------------------------------------- the rules


def test_a_new_or_empty_folder_is_claimed_and_marked(tmp_path):
    for folder in (tmp_path / "new" / "deep", tmp_path / "empty"):
        if folder.name == "empty":
            folder.mkdir()
        assert claim_output_folder(folder, "compare") == folder
        marker = json.loads((folder / MARKER).read_text())
        assert marker["format"] == "pkmcal-output" and marker["command"] == "compare" and marker["pkmcal"]
        assert output_command(folder) == "compare"
        claim_output_folder(folder, "compare")            # its own again: fine
    with pytest.raises(FileExistsError, match="is a file"):
        claim_output_folder(tmp_path / "empty" / MARKER, "demo")


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("owner", ["demo", "compare", "study", None])
def test_a_folder_of_another_command_is_refused_unless_forced(tmp_path, command, owner):
    folder = tmp_path / "out"
    summary = _made_by(folder, owner)
    if owner == command:
        claim_output_folder(folder, command)
        return
    with pytest.raises(OutputFolderError) as err:
        claim_output_folder(folder, command)
    msg = str(err.value)
    assert str(folder) in msg and "--force" in msg and f"`pkmcal {command}`" in msg
    assert (f"`pkmcal {owner}`" in msg) if owner else ("not empty (summary.md)" in msg)
    assert err.value.owner == owner and isinstance(err.value, FileExistsError)
    assert (folder / "summary.md").read_bytes() == summary
    assert output_command(folder) == owner
    claim_output_folder(folder, command, force=True)
    assert output_command(folder) == command and (folder / "summary.md").read_bytes() == summary


@pytest.mark.parametrize("marker", [b"", b"{", b"[1]", b'{"format": "x", "command": "demo"}', b"\xff\xfe"])
def test_a_damaged_marker_counts_as_no_marker(tmp_path, marker):
    folder = tmp_path / "out"
    folder.mkdir()
    (folder / MARKER).write_bytes(marker)
    (folder / "summary.md").write_text("# results\n")
    assert output_command(folder) is None
    with pytest.raises(OutputFolderError, match=r"not empty \(summary.md\)"):
        claim_output_folder(folder, "compare")


def test_a_folder_holding_only_a_marker_is_anyones(tmp_path):
    """A command that stopped on a bad input leaves its marked, empty folder; another may take it."""
    folder = tmp_path / "out"
    claim_output_folder(folder, "compare")
    claim_output_folder(folder, "demo")
    assert output_command(folder) == "demo"


def test_an_unmarked_folder_its_command_recognises_is_taken_back(tmp_path):
    folder = tmp_path / "old_demo"
    (folder / "sessions").mkdir(parents=True)
    claim_output_folder(folder, "demo", legacy=lambda f: (f / "sessions").is_dir())
    assert output_command(folder) == "demo"


# ---------------------------------------------------------------- the commands


@pytest.mark.parametrize("command", COMMANDS)
@pytest.mark.parametrize("owner", [c for c in COMMANDS] + [None])
def test_every_command_refuses_another_commands_folder_and_writes_nothing(tmp_path, capsys, command, owner):
    _bed_map(tmp_path)
    out = tmp_path / "out"
    summary = _made_by(out, owner)
    if owner == command:
        pytest.skip("its own folder: written as before (tested with each command)")
    before = sorted(p.name for p in out.iterdir())
    assert main(_argv(command, out)) == 2
    err = capsys.readouterr().err
    assert str(out) in err and "--force" in err and "Traceback" not in err
    assert sorted(p.name for p in out.iterdir()) == before
    assert (out / "summary.md").read_bytes() == summary


def test_compare_onto_a_demo_folder_is_refused_and_forced_writes(tmp_path, capsys):
    """The issue's example: ``pkmcal compare --out`` onto a demo's results folder."""
    _bed_map(tmp_path)
    out = tmp_path / "demo_out"
    summary = _made_by(out, "demo")
    (out / "sessions").mkdir()
    assert main(_argv("compare", out)) == 2
    assert "holds the results of `pkmcal demo`" in capsys.readouterr().err
    assert (out / "summary.md").read_bytes() == summary
    assert main(_argv("compare", out, ["--force"])) == 0
    assert (out / "summary.md").read_bytes() != summary and (out / "results.csv").is_file()
    assert output_command(out) == "compare" and (out / "sessions").is_dir()
    # and compare into its own folder again, as before
    assert main(_argv("compare", out)) == 0


def test_compare_marks_its_folder_and_the_demo_refuses_it(tmp_path, capsys):
    _bed_map(tmp_path)
    out = tmp_path / "cmp"
    assert main(_argv("compare", out)) == 0
    assert output_command(out) == "compare"
    capsys.readouterr()
    for extra in ([], ["--resume"]):
        assert main(_argv("demo", out, extra)) == 2
        assert "holds the results of `pkmcal compare`" in capsys.readouterr().err
    assert not (out / "sessions").exists()


def test_run_demo_and_run_compare_refuse_before_any_work(tmp_path, monkeypatch):
    out = tmp_path / "out"
    _made_by(out, "study")
    for call in (lambda: run_demo(out, protocol="quick", xy=False, progress=False),
                 lambda: run_compare(out, maps=str(_bed_map(tmp_path)), schemes="cubic")):
        with pytest.raises(OutputFolderError, match="`pkmcal study`"):
            call()
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "summary.md"]


@pytest.mark.parametrize("seed", ["-1", "-2053"])
@pytest.mark.parametrize("command", ["demo", "compare"])
def test_a_negative_seed_names_the_option_and_writes_nothing(tmp_path, capsys, command, seed):
    _bed_map(tmp_path)
    out = tmp_path / "out"
    assert main(_argv(command, out, ["--seed", seed])) == 2
    err = capsys.readouterr().err
    assert f"--seed must be a whole number >= 0" in err and f"got {seed}" in err
    assert not out.exists()


def test_a_study_folder_of_an_older_pkmcal_is_still_the_studys(tmp_path, capsys):
    """Unmarked but holding study.json: the study takes it back (and its own checks then decide),
    and marks it, so that the demo refuses it afterwards."""
    old = tmp_path / "old_study"
    old.mkdir()
    (old / "study.json").write_text('{"fingerprint": "another"}')
    assert main(_argv("study", old)) == 2
    err = capsys.readouterr().err
    assert "already holds a study" in err and "resume" in err, err
    assert output_command(old) == "study"
    assert main(_argv("study", old, ["--resume"])) == 2
    assert "holds the results of another study" in capsys.readouterr().err
    assert main(_argv("demo", old)) == 2
    assert "`pkmcal study`" in capsys.readouterr().err


def test_compare_again_into_its_folder_leaves_one_runs_results(tmp_path, capsys):
    """A second compare into the same --out removes what the first wrote and it did not (here the
    residual figures), keeps the user's own files, and a failed run leaves the first run's results."""
    _bed_map(tmp_path)
    out = tmp_path / "cmp"
    assert main(_argv("compare", out, ["--residual-figures", "1"])) == 0
    figures = sorted(p.name for p in out.glob("residuals_*"))
    assert figures, sorted(p.name for p in out.iterdir())
    (out / "notes.txt").write_text("mine\n")
    assert main(_argv("compare", out, ["--residual-figures", "0"])) == 0
    names = sorted(p.name for p in out.iterdir())
    assert not [n for n in names if n.startswith("residuals_")], names
    assert {"summary.md", "results.csv", "per_map.csv", "notes.txt"} <= set(names)
    summary = (out / "summary.md").read_bytes()
    assert main(_argv("compare", out, ["--schemes", "no-such-scheme"])) == 2
    assert sorted(p.name for p in out.iterdir()) == names and (out / "summary.md").read_bytes() == summary


@pytest.mark.parametrize("argv", [
    ["demo", "--heights", "0,0", "--no-progress"],
    ["demo", "--heights", "0,500", "--no-progress"],
    ["compare", "--map", "no-such-map.csv", "--no-progress"],
    ["study", "no-such-study.toml", "--no-progress"],
])
def test_a_refused_command_leaves_no_folder_behind(tmp_path, capsys, argv):
    out = tmp_path / "new"
    assert main([*argv, "--out", str(out)]) == 2
    assert "error:" in capsys.readouterr().err
    assert not out.exists(), sorted(p.name for p in out.iterdir())


def test_a_refusal_keeps_a_folder_that_was_there(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    assert main(["demo", "--heights", "0,0", "--no-progress", "--out", str(out)]) == 2
    assert out.is_dir()
