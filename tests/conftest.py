"""Fixtures shared by the whole suite."""

from pathlib import Path

import pytest

PROJECT_ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = PROJECT_ROOT / "scenarios"


@pytest.fixture(scope="session", autouse=True)
def compiled_controller() -> float:
    """The controller compiled (or loaded from numba's cache) once, before any test starts a node."""
    from controller import warm_up

    return warm_up()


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
