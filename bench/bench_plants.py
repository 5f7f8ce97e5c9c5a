"""Cost of one hull step: the plants package on the FMU, fmpy's simulate_fmu, and numpy.

Prints microseconds per step per hull for 1, 6 and 100 hulls, and each figure as a
ratio to the plants package in the same run (the machines here are noisy: compare
ratios, not absolute numbers across runs).

    python bench/bench_plants.py [--steps 4000]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from fmpy import simulate_fmu

from fmu_build import ensure_fmu
from plants import FmuPlant
from plants.numpy_hull import NumpyHullPlant

PAPER_HULL = dict(m11=120e3, m22=177.9e3, m33=636e5, du=215e2, dv=147e3, dr=802e4)
DT_S = 0.01


def _plant_us_per_hull_step(plant, n_hulls: int, steps: int) -> float:
    plant.setup(np.zeros((n_hulls, 6)))
    tau = np.column_stack([np.full(n_hulls, 5e5), np.full(n_hulls, 1e6)])
    best = np.inf
    for _ in range(3):
        start = time.perf_counter()
        for _ in range(steps):
            plant.step(tau, DT_S)
            plant.state()
        best = min(best, time.perf_counter() - start)
    return best / (steps * n_hulls) * 1e6


def _simulate_fmu_us_per_step(fmu, steps: int) -> float:
    best = np.inf
    for _ in range(3):
        start = time.perf_counter()
        simulate_fmu(str(fmu), stop_time=steps * DT_S, step_size=DT_S, output_interval=DT_S,
                     start_values={"tau_u": 5e5, "tau_r": 1e6}, output=["x", "y", "psi", "u", "v", "r"])
        best = min(best, time.perf_counter() - start)
    return best / steps * 1e6


def main(steps: int):
    fmu = ensure_fmu()
    rows = []
    for n in (1, 6, 100):
        n_steps = max(200, steps // max(1, n // 6))
        ids = range(1, n + 1)
        with FmuPlant(fmu, ids) as plant:
            fmu_us = _plant_us_per_hull_step(plant, n, n_steps)
        with NumpyHullPlant(ids, PAPER_HULL) as plant:
            numpy_us = _plant_us_per_hull_step(plant, n, n_steps)
        rows.append((n, fmu_us, numpy_us))
    sim_us = _simulate_fmu_us_per_step(fmu, steps)
    print(f"us per step per hull, dt = {DT_S} s (best of 3), ratio to the plants package on the FMU")
    print(f"{'hulls':>6} {'plants (FMU)':>14} {'numpy Eq. 1':>18} {'fmpy simulate_fmu':>24}")
    for n, fmu_us, numpy_us in rows:
        sim = f"{sim_us:8.2f} ({sim_us / fmu_us:4.1f}x)" if n == 1 else f"{'-':>15}"
        print(f"{n:>6} {fmu_us:14.2f} {numpy_us:10.2f} ({numpy_us / fmu_us:4.1f}x) {sim:>24}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=4000)
    main(parser.parse_args().steps)
