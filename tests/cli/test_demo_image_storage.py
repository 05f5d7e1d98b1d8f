"""pkmcal demo --image-storage / --crop-px (issue 13, item 6): refused before anything is measured.

How each storage writes and processes its images is tested on the procedure itself
(tests/workflow/test_image_storage.py); here only the command's options.
"""

import pytest

from pkmcal.cli import main


def test_a_crop_too_small_is_refused_before_anything_is_measured(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--quick", "--no-progress", "--image-storage", "crop", "--crop-px", "10",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "--image-storage / --crop-px: crop_px must be a whole number of pixels of at least 64, got 10" in err
    assert not (out / "sessions").exists()


def test_an_unknown_storage_is_a_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["demo", "--quick", "--image-storage", "small", "--out", str(tmp_path / "d")])
    assert exc.value.code == 2
    assert "invalid choice: 'small' (choose from 'full', 'crop', 'none')" in capsys.readouterr().err


def test_the_help_says_what_each_storage_costs(capsys):
    with pytest.raises(SystemExit):
        main(["demo", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--image-storage {full,crop,none}" in text and "567 KB a stop, measured" in text
    assert "223 KB a stop at 480 px" in text and "--crop-px PX" in text
