"""Suite-wide set-up: every test process (each pytest-xdist worker, each run) apart from the others.

What a simulated cell uses is its own already: a udp_multicast group and a free port of its own
(``sim_backend.sim_cell.private_bus_config``; the group alone separates buses too, see
``MulticastCanBus``), its sockets and pty links in a temporary dir. What a test leaves to the
defaults would be shared with the other workers and with whoever else uses this machine: the
state dir (``$XDG_STATE_HOME/deltacell``: the cycle log, tokens, calibration), which each worker
gets here in a temporary dir of its own; subprocesses (``deltacell`` CLIs, daemons) inherit it.
No test is rerun: a simulated-cell test that fails, fails.

Hypothesis runs without its per-example deadline: the tests assert behaviour, never timings (a
200 ms deadline failed a pure codec round trip when the machine was busy).
"""
import os

import pytest
from hypothesis import settings

settings.register_profile("deltacell", deadline=None)
settings.load_profile("deltacell")


@pytest.fixture(scope="session", autouse=True)
def _state_dir_of_this_worker(tmp_path_factory):
    before = os.environ.get("XDG_STATE_HOME")
    os.environ["XDG_STATE_HOME"] = str(tmp_path_factory.mktemp("xdg-state"))
    yield
    if before is None:
        os.environ.pop("XDG_STATE_HOME", None)
    else:
        os.environ["XDG_STATE_HOME"] = before
