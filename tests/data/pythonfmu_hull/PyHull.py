"""usv3dof's hull (Eq. 1 of the paper, fmu_build/usv3dof/README.md) written for pythonfmu 0.7:
the same variable names, start values and fixed RK4 sub-steps, so that it swaps in for the C
FMU. tests/test_hulls_pythonfmu.py builds it with `python -m pythonfmu build`.

With the environment variable PYHULL_ABORT_AT_TERMINATE set, fmi2Terminate aborts the process
the FMU runs in: pythonfmu's own crash at exit, made certain, for the test that the host's
results and exit code survive it.
"""

import math
import os

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real

STATE = ("x", "y", "psi", "u", "v", "r")
HULL = dict(m11=120e3, m22=177.9e3, m33=636e5, du=215e2, dv=147e3, dr=802e4)
#: fmu_build/fmi2/engine.h's slack on h / h_max: 0.07 / 0.01 must be 7 sub-steps, not 8.
SUBSTEP_SLACK = 1e-12


class PyHull(Fmi2Slave):
    description = "usv3dof (Eq. 1, NED, SI) in Python: a pythonfmu 0.7 test hull"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        tunable = dict(causality=Fmi2Causality.parameter, variability=Fmi2Variability.tunable)
        for name in ("tau_u", "tau_v", "tau_r"):
            setattr(self, name, 0.0)
            self.register_variable(Real(name, causality=Fmi2Causality.input))
        for name in STATE:
            setattr(self, name, 0.0)
            self.register_variable(Real(name, causality=Fmi2Causality.output))
        for name, value in HULL.items():
            setattr(self, name, value)
            self.register_variable(Real(name, **tunable))
        for name in STATE:
            setattr(self, name + "0", 0.0)
            self.register_variable(Real(name + "0", **tunable))
        self.h_max = 0.01
        self.register_variable(Real("h_max", **tunable))

    def exit_initialization_mode(self):
        for name in STATE:
            setattr(self, name, getattr(self, name + "0"))

    def _derivatives(self, s):
        x, y, psi, u, v, r = s
        return (u * math.cos(psi) - v * math.sin(psi),                           # Eq. 1, J(psi) nu, north
                u * math.sin(psi) + v * math.cos(psi),                           # Eq. 1, J(psi) nu, east
                r,                                                               # Eq. 1, J(psi) nu, heading
                (self.m22 * v * r - self.du * u + self.tau_u) / self.m11,        # Eq. 1, surge
                (-self.m11 * u * r - self.dv * v + self.tau_v) / self.m22,       # Eq. 1, sway
                ((self.m11 - self.m22) * u * v - self.dr * r + self.tau_r) / self.m33)  # Eq. 1, yaw

    def do_step(self, current_time, step_size):
        n = max(1, math.ceil(step_size / self.h_max * (1.0 - SUBSTEP_SLACK)))
        h = step_size / n
        s = [getattr(self, name) for name in STATE]
        for _ in range(n):
            k1 = self._derivatives(s)
            k2 = self._derivatives([a + 0.5 * h * k for a, k in zip(s, k1)])
            k3 = self._derivatives([a + 0.5 * h * k for a, k in zip(s, k2)])
            k4 = self._derivatives([a + h * k for a, k in zip(s, k3)])
            s = [a + h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4) for a, b1, b2, b3, b4 in zip(s, k1, k2, k3, k4)]
        for name, value in zip(STATE, s):
            setattr(self, name, value)
        return True

    def terminate(self):
        if os.environ.get("PYHULL_ABORT_AT_TERMINATE"):
            os.abort()
