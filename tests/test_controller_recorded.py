"""control_step against the outputs recorded from the numpy controller (tests/data/controller_cases.npz).

The file and how it is made: bench/record_controller_cases.py. Floats must agree within 1e-12,
absolute up to magnitude 1 and relative above it (the yaw moments reach 1e9 N m, where 1e-12
absolute is below one ulp); flags and counts exactly. Not bit for bit: on the machine that
recorded them swarms of up to 16 USVs agreed to the last bit, on another CPU (2026-12-23) numpy's
transcendental functions and the compiled ones differ there by up to 3.2e-14.
"""

import sys

import numpy as np
import pytest

from conftest import PROJECT_ROOT

sys.path.insert(0, str(PROJECT_ROOT / "bench"))
from record_controller_cases import GROUPS, OUT, cases_of, load_group  # noqa: E402

TOL = 1e-12


def _cases(group):
    with np.load(OUT) as data:
        return list(cases_of(load_group(data, group)))


@pytest.mark.parametrize("group", GROUPS)
def test_control_step_equals_the_recorded_numpy_outputs(group):
    from controller import control_step

    cases = _cases(group)
    assert len(cases) > 100
    for label, args, velocities, expected in cases:
        out, nxt = control_step(*args, obstacle_velocities=velocities)
        got = {**{k: getattr(out, k) for k in expected if hasattr(out, k)},
               "next_psi_a": nxt.psi_a, "next_psi_a_dot": nxt.psi_a_dot}
        for key, want in expected.items():
            have = np.asarray(got[key])
            if want.dtype == bool or np.issubdtype(want.dtype, np.integer):
                assert np.array_equal(have, want), (label, key)
                continue
            with np.errstate(invalid="ignore"):  # inf - inf where both are inf
                err = np.where(have == want, 0.0, np.abs(have - want) / np.maximum(1.0, np.abs(want)))
            assert np.all(err <= TOL), (label, key, float(np.max(err)))
