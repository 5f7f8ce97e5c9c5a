"""Fixtures shared by the whole suite."""

from pathlib import Path

import pytest

PROJECT_ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = PROJECT_ROOT / "scenarios"


def pytest_sessionstart(session):
    """Compile the controller (or load it from numba's cache) once, before any test starts a node.

    Here and not in a fixture: on a clean clone the compilation took 195 s on a quiet 2-core machine,
    and pytest-timeout's 300 s cover a test's fixtures too; under load the session fixture timed out
    and every test of the run failed with it.
    """
    from controller import warm_up

    warm_up()


@pytest.fixture(scope="session")
def usv3dof_fmu() -> Path:
    """The project's hull FMU, built once per session when missing or stale."""
    from fmu_build import ensure_fmu

    return ensure_fmu("usv3dof")


@pytest.fixture(scope="session")
def faulty_fmu(tmp_path_factory) -> Path:
    """The test-only hull FMU that fails on demand (tests/faulty_fmu/), built once per session."""
    from faulty_fmu.build import build_faulty_fmu

    return build_faulty_fmu(tmp_path_factory.mktemp("faulty_fmu"))


@pytest.fixture(autouse=True)
def same_scheduler_after_each_test():
    """A test that leaves this process under SCHED_FIFO (the bridge's command line called in process did)
    hands the policy to every node process the later tests start, and they starve the host."""
    import os

    before = os.sched_getscheduler(0)
    yield
    assert os.sched_getscheduler(0) == before, "the test changed the test process's scheduling policy"
