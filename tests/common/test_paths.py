"""pkmcal.common.paths: an output is never an input (by any path), never a folder; disk errors name it."""

import errno
import os

import pytest

from pkmcal.common.paths import OutputPathError, check_output, same_file, writing


@pytest.fixture
def job(tmp_path):
    p = tmp_path / "job.gcode"
    p.write_bytes(b"G1 X0 Y0 Z1\n")
    return p


def test_same_file_names_the_relation(tmp_path, job):
    (tmp_path / "sub").mkdir()
    (tmp_path / "link.gcode").symlink_to(job)
    os.link(job, tmp_path / "hard.gcode")
    (tmp_path / "linked_dir").symlink_to(tmp_path / "sub")
    assert same_file(job, job) == "is"
    assert same_file(tmp_path / "." / "job.gcode", job) == "is"
    assert same_file(tmp_path / "sub" / ".." / "job.gcode", job) == "resolves to"
    assert same_file(tmp_path / "new" / ".." / "job.gcode", job) == "resolves to"     # folders not there yet
    assert same_file(tmp_path / "link.gcode", job) == "is a symbolic link to"
    assert same_file(tmp_path / "hard.gcode", job) == "is a hard link of"
    assert same_file(tmp_path / "linked_dir" / ".." / "job.gcode", job) == "resolves to"   # .. of the link target
    assert same_file(tmp_path / "other.gcode", job) is None
    (tmp_path / "copy.gcode").write_bytes(job.read_bytes())
    assert same_file(tmp_path / "copy.gcode", job) is None                       # same bytes, another file


def test_a_symbolic_link_loop_is_not_a_crash(tmp_path, job):
    (tmp_path / "a").symlink_to(tmp_path / "b")
    (tmp_path / "b").symlink_to(tmp_path / "a")
    assert same_file(tmp_path / "a", job) is None


@pytest.mark.parametrize("make", ["same", "dotted", "symlink", "hardlink"])
def test_check_output_refuses_every_path_to_an_input(tmp_path, job, make):
    out = {"same": lambda: job, "dotted": lambda: tmp_path / "x" / ".." / job.name,
           "symlink": lambda: (tmp_path / "l").symlink_to(job) or tmp_path / "l",
           "hardlink": lambda: os.link(job, tmp_path / "h") or tmp_path / "h"}[make]()
    with pytest.raises(OutputPathError, match="the compensated job is the input file") as info:
        check_output(out, None, tmp_path / "cal.json", job, what="compensated job")
    assert info.value.input == str(job) and info.value.path == str(out)
    assert str(job) in str(info.value) and "another file" in str(info.value)
    assert job.read_bytes() == b"G1 X0 Y0 Z1\n"


def test_check_output_refuses_a_folder_and_passes_a_new_file(tmp_path, job):
    with pytest.raises(OutputPathError, match="is an existing folder") as info:
        check_output(tmp_path, job, what="height map")
    assert str(info.value).startswith(f"{tmp_path}: the height map")
    assert check_output(tmp_path / "out.gcode", job) == tmp_path / "out.gcode"
    assert check_output(str(tmp_path / "out.gcode")) == tmp_path / "out.gcode"


@pytest.mark.parametrize("err,hint", [(errno.ENOSPC, "free some space"), (errno.EACCES, "may write to"),
                                      (errno.EISDIR, "check the path")])
def test_writing_names_the_output(tmp_path, err, hint):
    out = tmp_path / "out.csv"
    with pytest.raises(OutputPathError) as info:
        with writing(out, "error map"):
            raise OSError(err, os.strerror(err), str(tmp_path / ".out.csv.abc.tmp"))
    msg = str(info.value)
    assert msg.startswith(f"{out}: cannot write the error map: {os.strerror(err)}") and hint in msg
    assert ".tmp" not in msg and isinstance(info.value.__cause__, OSError)


def test_writing_lets_other_errors_through(tmp_path):
    with pytest.raises(KeyError):
        with writing(tmp_path / "x"):
            raise KeyError("x")
    with writing(tmp_path / "x"):
        pass
