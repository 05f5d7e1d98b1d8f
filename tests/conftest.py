"""pytest options of the test suite: ``--hardware=RIGFILE`` runs tests/drivers/test_hardware.py on a real rig.

Without the option every hardware test is skipped. With it, the ``hardware_rig``
fixture opens the rig the file describes (once per module) and closes it after::

    python -m pytest tests/drivers/test_hardware.py --hardware=my_rig.toml

A simulated rig file (``examples/rigs/sim.toml``) works too: a dry run of the
hardware tests themselves.
"""

import pytest


def pytest_addoption(parser):
    parser.addoption("--hardware", action="store", default=None, metavar="RIGFILE",
                     help="run the hardware tests (tests/drivers/test_hardware.py) on the rig described by RIGFILE; "
                          "they are skipped without it")


@pytest.fixture(scope="module")
def hardware_rig(request):
    """The Rig of ``--hardware=RIGFILE``, or a skip ("needs --hardware=RIGFILE")."""
    path = request.config.getoption("--hardware")
    if not path:
        pytest.skip("needs --hardware=RIGFILE (a rig file describing the machine, indicator and camera)")
    from pkmcal.drivers import load_rig_file

    rig = load_rig_file(path).open()
    try:
        yield rig
    finally:
        rig.close()
