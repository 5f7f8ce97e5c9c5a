"""Controller time per step for swarms of several sizes.

    python bench/bench_controller.py            # a run's step (ControlStep), 6 / 100 / 1000 USVs, safety on and off
    python bench/bench_controller.py --pairs    # dense vs grid pair searches
    python bench/bench_controller.py --compile  # numba: first call with an empty cache, then from the cache
    python bench/bench_controller.py --cutoff   # safety layer: the swarm's widest pair cutoff (S8) vs each pair's

Swarms are drawn uniformly at the density of one USV per 420 m^2 (about three
neighbours within R_r = 20 m each), with 5 obstacles, all at rest headings random;
the hull is the paper's 13 m USV. The figure is the median over repeated calls of one
step, measured after half a second of warm-up calls (compiled, the filter's matrix exponential
cached, and the CPU up to speed: `WARM_UP_S`),
of `ControlStep` (what the in-process loop and the controller node call: the fleet's
arguments packed once) and, for comparison, of the one-off `control_step`.
--cutoff runs the safety layer at n = 1000 over the pairs within the swarm-wide cutoff
(near + 2 max rho, what S8 was before each pair had its own) and within each pair's own
(near + rho_i + rho_j), with 0, 1 and 10 USVs at 15 m/s among the rest, in one process.
--compile times fresh processes: `import controller` and the first control_step, once
with an empty NUMBA_CACHE_DIR (compiles) and once more with the cache it left.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from controller import (  # noqa: E402
    ControllerParams,
    ControlStep,
    HullModel,
    NeighbourSearch,
    TaskCommand,
    candidate_pairs,
    control_step,
    initial_filter_state,
    obstacle_pairs_within,
    pair_cutoff_m,
    safety_filter,
    usv_pairs_within,
)

PAPER_HULL = dict(m11=120e3, m22=177.9e3, m33=636e5, du=215e2, dv=147e3, dr=802e4)
AREA_PER_USV_M2 = 420.0


def _swarm(n: int, m: int, rng: np.random.Generator):
    side = np.sqrt(n * AREA_PER_USV_M2)
    eta = np.column_stack((rng.uniform(0, side, (n, 2)), rng.uniform(-np.pi, np.pi, n)))
    nu = np.column_stack((rng.normal(0, 2, n), rng.normal(0, 0.5, n), rng.normal(0, 0.05, n)))
    obstacles = rng.uniform(0, side, (m, 2))
    return eta, nu, obstacles, side


#: Calls before the timed ones: on this VM the first few hundred calls of a step run up to twice as slow
#: (6 USVs: a median of 95 us over 300 calls after one warm-up call, 54 us over 3000; 2026-12-24).
WARM_UP_S = 0.5


def _median_us(fn, repeats: int) -> float:
    warm_until = time.perf_counter() + WARM_UP_S
    fn()
    while time.perf_counter() < warm_until:
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e6 * statistics.median(times)


def bench_control_step(sizes: list[int], m: int, repeats: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    on, off = ControllerParams(), ControllerParams(safety_filter="off")
    print(f"ControlStep (a run's step) and control_step, {m} obstacles, median of {repeats} calls")
    print(f"{'n':>6} {'us/step':>10} {'us/USV':>8} {'no safety':>10} {'control_step':>13} {'pairs<R_r':>10}")
    for n in sizes:
        eta, nu, obstacles, side = _swarm(n, m, rng)
        hull = HullModel.uniform(n, **PAPER_HULL)
        command = TaskCommand(X_h=np.array([side / 2, side / 2, 80.0]), X_h_dot=np.array([3.0, 4.0, 0.0]))
        r_o = np.full(m, on.obstacle_safe_radius_m)
        R_o = np.full(m, on.obstacle_avoid_radius_m)
        state = initial_filter_state(eta)
        us_on, us_off = (
            _median_us(lambda step=ControlStep(hull, p, 0.01): step(eta, nu, command, obstacles, r_o, R_o, state),
                       repeats)
            for p in (on, off))
        us_once = _median_us(lambda: control_step(eta, nu, command, obstacles, r_o, R_o, hull, on, state, 0.01),
                             repeats)
        pairs = len(usv_pairs_within(eta[:, :2], on.usv_avoid_radius_m))
        print(f"{n:>6} {us_on:>10.1f} {us_on / n:>8.2f} {us_off:>10.1f} {us_once:>13.1f} {pairs:>10}")


def bench_pair_search(repeats: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    print(f"USV pairs within 20 m, median of {repeats} calls [us]")
    print(f"{'n':>6} {'dense':>8} {'grid':>8} {'auto':>8}")
    searches = (NeighbourSearch.DENSE, NeighbourSearch.GRID, NeighbourSearch.AUTO)
    for n in (6, 32, 64, 100, 200, 1000):
        p = np.ascontiguousarray(_swarm(n, 0, rng)[0][:, :2])
        row = [_median_us(lambda s=s: usv_pairs_within(p, 20.0, s), repeats) for s in searches]
        print(f"{n:>6} " + " ".join(f"{t:>8.1f}" for t in row))
    print(f"USV-obstacle pairs within 50 m, median of {repeats} calls [us]")
    print(f"{'n':>6} {'m':>5} {'dense':>8} {'grid':>8} {'auto':>8}")
    for n in (6, 100, 1000):
        for m in (1, 5, 8, 20, 64, 200):
            eta, _, obstacles, _ = _swarm(n, m, rng)
            p, R = np.ascontiguousarray(eta[:, :2]), np.full(m, 50.0)
            row = [_median_us(lambda s=s: obstacle_pairs_within(p, obstacles, R, s), repeats) for s in searches]
            print(f"{n:>6} {m:>5} " + " ".join(f"{t:>8.1f}" for t in row))


def bench_cutoff(repeats: int, seed: int, n: int = 1000) -> None:
    rng = np.random.default_rng(seed)
    params = ControllerParams()
    print(f"safety layer, {n} USVs, 5 obstacles at rest, median of {repeats} calls")
    print(f"{'at 15 m/s':>9} {'swarm pairs':>11} {'us':>8} {'own pairs':>10} {'us':>8} {'ratio':>6}")
    for fast in (0, 1, 10):
        eta, nu, obstacles, _ = _swarm(n, 5, rng)
        nu[:fast] = [15.0, 0.5, 0.1]
        hull = HullModel.uniform(n, **PAPER_HULL)
        tau = rng.uniform(-1e5, 3e5, n)
        r_o = np.full(5, params.obstacle_safe_radius_m)
        still = np.zeros_like(obstacles)
        widest = 1.01 * pair_cutoff_m(eta, nu, hull, params).max()
        swarm_pairs = usv_pairs_within(np.ascontiguousarray(eta[:, :2]), widest)
        swarm_pairs = (swarm_pairs[:, 0].copy(), swarm_pairs[:, 1].copy())
        own_pairs = candidate_pairs(eta, nu, hull, params)
        us_swarm, us_own = (_median_us(lambda p=p: safety_filter(eta, nu, tau, obstacles, still, r_o, hull, params,
                                                                 pairs=p), repeats)
                            for p in (swarm_pairs, own_pairs))
        print(f"{fast:>9} {swarm_pairs[0].size:>11} {us_swarm:>8.0f} {own_pairs[0].size:>10} {us_own:>8.0f} "
              f"{us_swarm / us_own:>6.1f}")


_FIRST_STEP = """
import time
t0 = time.perf_counter()
import controller
t1 = time.perf_counter()
controller.warm_up()
t2 = time.perf_counter()
print(f"{t1 - t0:.2f} {t2 - t1:.2f}")
"""


def bench_compile() -> None:
    root = Path(__file__).resolve().parent.parent
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, PYTHONPATH=str(root))
        print("fresh process: import controller [s], first control step [s]")
        for label in ("empty cache", "from the cache"):
            out = subprocess.run([sys.executable, "-c", _FIRST_STEP], env=env, capture_output=True, text=True,
                                 check=True).stdout.split()
            print(f"{label:>15}: import {out[0]} s, first step {out[1]} s")


def main(sizes: list[int], obstacles: int, repeats: int, seed: int, pairs: bool, compile_: bool,
         cutoff: bool) -> None:
    if cutoff:
        bench_cutoff(repeats, seed)
    elif compile_:
        bench_compile()
    elif pairs:
        bench_pair_search(repeats, seed)
    else:
        bench_control_step(sizes, obstacles, repeats, seed)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[6, 100, 1000])
    parser.add_argument("--obstacles", type=int, default=5)
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pairs", action="store_true", help="time the pair searches instead")
    parser.add_argument("--compile", action="store_true", help="time numba's compilation and cache instead")
    parser.add_argument("--cutoff", action="store_true", help="time the safety layer's pair cutoff (S8) instead")
    args = parser.parse_args()
    main(args.sizes, args.obstacles, args.repeats, args.seed, args.pairs, args.compile, args.cutoff)
