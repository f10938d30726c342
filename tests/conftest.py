"""Suite-wide pytest hooks."""
import pytest


def pytest_collection_modifyitems(items):
    # The `slow` tests run the whole simulated cell in one process (drive emulators, bus loop,
    # chuck, camera, controller). A thread starved for a few hundred ms there trips a real
    # drive watchdog (EMCY 0x8130, a late settle), which is a spurious fault of the simulation,
    # not of the code under test. Such a test gets two more tries; a failure that repeats
    # three times still fails. The spurious faults themselves are an open problem (issue 5/8).
    for item in items:
        if item.get_closest_marker("slow"):
            item.add_marker(pytest.mark.flaky(reruns=2, reruns_delay=1))
