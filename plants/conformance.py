"""A conformance check that every `Plant` implementation must pass."""

from __future__ import annotations

from typing import Callable

import numpy as np

from plants.base import Plant, PlantError
from plants.hull import HULL_PARAMETER_ROLES


class ConformanceError(AssertionError):
    """A plant broke the interface contract; the message lists every broken rule."""


def _steps(plant: Plant, taus: np.ndarray, dt_s: float) -> np.ndarray:
    states = []
    for tau in taus:
        plant.step(tau, dt_s)
        states.append(plant.state())
    return np.array(states)


def check_plant_conformance(make_plant: Callable[[], Plant], initial_state: np.ndarray,
                            dt_s: float = 0.05, n_steps: int = 40, seed: int = 0) -> None:
    """Raise `ConformanceError` unless plants from `make_plant` keep the interface contract.

    Checked: state shape and copy semantics, time = start + steps x dt, hull parameters
    shaped (k,), bitwise-deterministic reset (setup again) and step across fresh
    instances, and a clear error (PlantError or ValueError) on NaN tau, a bad step
    size and a badly shaped initial state.
    """
    rng = np.random.default_rng(seed)
    problems: list[str] = []
    initial_state = np.asarray(initial_state, dtype=float)
    k = initial_state.shape[0]
    taus = np.column_stack([rng.uniform(-2e5, 1e6, n_steps * k), rng.uniform(-1e8, 1e8, n_steps * k)])
    taus = taus.reshape(n_steps, k, 2)

    with make_plant() as plant:
        if len(plant.vehicle_ids) != k:
            problems.append(f"vehicle_ids has {len(plant.vehicle_ids)} entries for {k} initial states")
        plant.setup(initial_state, start_time_s=2.0)
        s0 = plant.state()
        if s0.shape != (k, 6):
            problems.append(f"state() shape {s0.shape}, expected {(k, 6)}")
        elif not np.allclose(s0, initial_state, rtol=0, atol=1e-12):
            problems.append("state() after setup() differs from the initial state")
        s0[:] = np.nan
        if np.isnan(plant.state()).any():
            problems.append("state() returns a view that callers can corrupt, not a copy")
        first = _steps(plant, taus, dt_s)
        expected_t = 2.0 + n_steps * dt_s
        if plant.time_s != 2.0 + n_steps * dt_s:
            problems.append(f"time_s = {plant.time_s!r} after {n_steps} steps, expected {expected_t!r}")
        if np.array_equal(first[-1], initial_state):
            problems.append("state did not change under non-zero tau")
        params = plant.hull_parameters()
        for role in HULL_PARAMETER_ROLES:
            if role not in params or np.shape(params[role]) != (k,):
                problems.append(f"hull_parameters()[{role!r}] missing or not shaped ({k},)")
        plant.setup(initial_state, start_time_s=2.0)
        again = _steps(plant, taus, dt_s)
        if not np.array_equal(first, again):
            problems.append(f"reset is not deterministic: max difference {np.max(np.abs(first - again)):.3g}")

        for bad, what in ((lambda: plant.step(np.full((k, 2), np.nan), dt_s), "NaN tau"),
                          (lambda: plant.step(np.zeros((k, 2)), 0.0), "dt = 0"),
                          (lambda: plant.step(np.zeros((k, 2)), -dt_s), "dt < 0"),
                          (lambda: plant.setup(np.zeros((k + 1, 6))), "initial state of wrong shape")):
            plant.setup(initial_state)
            try:
                bad()
            except (PlantError, ValueError):
                pass
            else:
                problems.append(f"{what} was accepted without an error")

    with make_plant() as fresh:
        fresh.setup(initial_state, start_time_s=2.0)
        other = _steps(fresh, taus, dt_s)
        if not np.array_equal(first, other):
            problems.append("two fresh plants given the same inputs disagree")

    if problems:
        raise ConformanceError("plant conformance failed:\n- " + "\n- ".join(problems))
