"""Fixtures shared by the whole suite."""

from pathlib import Path

import pytest

PROJECT_ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = PROJECT_ROOT / "scenarios"


@pytest.fixture(scope="session")
def usv3dof_fmu() -> Path:
    """The project's hull FMU, built once per session when missing or stale."""
    from fmu_build import ensure_fmu

    return ensure_fmu("usv3dof")
