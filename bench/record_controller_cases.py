"""Record control-step inputs and outputs into tests/data/controller_cases.npz (tests/test_controller_recorded.py).

    python3 bench/record_controller_cases.py           # re-record every case with the controller as it is
    python3 bench/record_controller_cases.py --moving  # re-record the moving-obstacle group only
    python3 bench/record_controller_cases.py --moving --root ../main  # ... with another checkout's code

The file was written by the numpy controller of commit 827b3c3 (before issue 12's compiled step,
`--root` on a checkout of it), so the test holds the compiled step to it. Cases, each one call of `controller.control_step`:

- steps of the paper's simulations 1 and 2 in process on the hull FMU, each run three ways: as the
  scenario file says (safety layer on), with the layer off, and under the "paper-printed" preset;
  every 80th step plus 40 steps where a barrier or the safety layer acts;
- random swarms of n = 6, 40 and 200 (several seeds for the small ones) with obstacles, under five
  controllers: default, default without the safety layer, "paper-printed" with and without it, and
  a mixed fleet (two hulls, each with its own actuator limits, gains "from_hull", sigma "mean_square").

Two groups: "moving", the steps of sim 2 (whose ships move, even a step where they are at rest
comes from a run they steered) and the random cases with ships; "static", the rest (every obstacle
at rest, or none). A change to how the controller treats moving obstacles re-records "moving" with
`--moving` and leaves "static" as it was, which still has to pass unchanged.

Layout, for each group G: per case G/n, G/m, G/dt, G/params (row of `params_json`), G/label, G/X_h,
G/X_h_dot and the scalar outputs; per USV (rows of all cases one after the other) G/eta, G/nu,
G/psi_a, G/psi_a_dot, G/hull (m11 m22 m33 du dv dr tau_u_max tau_r_max, NaN limits meaning "the
fleet's") and the per-USV outputs; per obstacle G/obstacles, G/obstacle_velocities, G/r_o, G/R_o.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
# --root is read before the imports: the controller recorded is that checkout's (say, main's numpy
# controller with a change this branch has not compiled yet); the file is still this one's.
CODE_ROOT = Path(sys.argv[sys.argv.index("--root") + 1]).resolve() if "--root" in sys.argv[:-1] else ROOT
sys.path.insert(0, str(CODE_ROOT))

import controller  # noqa: E402
import usv_swarm.loop  # noqa: E402
from controller import ControllerParams, FilterState, HullModel, TaskCommand, wrap_angle  # noqa: E402
from usv_swarm.inprocess import run_inprocess  # noqa: E402
from usv_swarm.scenario import load_scenario  # noqa: E402

OUT = ROOT / "tests" / "data" / "controller_cases.npz"
SCENARIOS = CODE_ROOT / "scenarios"
GROUPS = ("static", "moving")
PAPER_HULL = dict(m11=120e3, m22=177.9e3, m33=636e5, du=215e2, dv=147e3, dr=802e4)
OTTER = dict(m11=60.5, m22=137.5, m33=45.265, du=77.55443234836703, dv=30.602324560217358, dr=130.42232573467626)
HULL_FIELDS = ("m11", "m22", "m33", "du", "dv", "dr")
EVERY_STEP = 80
ACTIVE_STEPS = 40

PER_USV_OUT = ("tau_u", "tau_r", "psi_err", "theta", "sliding_surface")
FLAGS_OUT = ("saturated_u", "saturated_r", "safety_active", "safety_braking", "safety_unavoidable_usv",
             "safety_unavoidable_obstacle")
PER_CASE_OUT = ("min_usv_distance_m", "min_obstacle_distance_m", "usv_pairs_inside_safe",
                "obstacle_pairs_inside_safe", "min_safety_barrier_m")


def params_json(params: ControllerParams) -> str:
    return json.dumps({f.name: getattr(params, f.name) for f in dataclasses.fields(params)}, sort_keys=True)


#: Fields added to ControllerParams after a group was recorded, at the value of the law it was
#: recorded under (the circulation C1 came after the static group, the centre rows of J_s^+
#: after every group).
RECORDED_BEFORE = {"obstacle_circulation": 0.0, "centre_feedback": "transpose"}


def params_from_json(text: str) -> ControllerParams:
    return ControllerParams(**{**RECORDED_BEFORE, **json.loads(text)})


def hull_rows(hull: HullModel) -> np.ndarray:
    limits = [np.full(hull.n, np.nan) if a is None else a for a in (hull.tau_u_max_n, hull.tau_r_max_nm)]
    return np.column_stack([getattr(hull, f) for f in HULL_FIELDS] + limits)


def hull_from_rows(rows: np.ndarray) -> HullModel:
    limits = [None if np.isnan(rows[:, k]).any() else rows[:, k] for k in (6, 7)]
    return HullModel(**{f: rows[:, k] for k, f in enumerate(HULL_FIELDS)}, tau_u_max_n=limits[0],
                     tau_r_max_nm=limits[1])


@dataclasses.dataclass
class Case:
    label: str
    args: tuple      # control_step's positional arguments
    obstacle_velocities: np.ndarray
    from_moving_run: bool = False

    @property
    def group(self) -> str:
        return "moving" if self.from_moving_run or np.any(self.obstacle_velocities != 0.0) else "static"

    def run(self):
        return controller.control_step(*self.args, obstacle_velocities=self.obstacle_velocities)


def _copy(value):
    return np.array(value, dtype=float, copy=True) if isinstance(value, np.ndarray) else value


def sim_cases(name: str, variant: str) -> list[Case]:
    """Steps of one in-process run of scenarios/NAME.toml, the controller changed as `variant` says."""
    scenario = load_scenario(SCENARIOS / f"{name}.toml")
    if variant == "safety_off":
        scenario = dataclasses.replace(scenario, controller=dataclasses.replace(scenario.controller,
                                                                                safety_filter="off"))
    elif variant == "printed":
        scenario = dataclasses.replace(scenario, controller=ControllerParams.from_preset("paper-printed"))
    seen: list[tuple[Case, bool]] = []
    # The loop calls a ControlStep since issue 12; a checkout from before it (--root) calls control_step.
    prepared = getattr(usv_swarm.loop, "ControlStep", None)

    def record(args, obstacle_velocities, out):
        eta, nu, command, obs, r_o, R_o, hull, params, state, dt = args
        copied = (_copy(eta), _copy(nu), TaskCommand(X_h=command.X_h.copy(), X_h_dot=command.X_h_dot.copy()),
                  _copy(np.asarray(obs, dtype=float)), _copy(np.asarray(r_o, dtype=float)),
                  _copy(np.asarray(R_o, dtype=float)), hull, params,
                  FilterState(psi_a=state.psi_a.copy(), psi_a_dot=state.psi_a_dot.copy()), dt)
        acting = bool(out.safety_active.any() or out.min_usv_distance_m < np.inf
                      or out.min_obstacle_distance_m < np.inf)
        velocities = np.zeros((len(r_o), 2)) if obstacle_velocities is None else _copy(obstacle_velocities)
        seen.append((Case(f"{name}:{variant}:step {len(seen)}", copied, velocities), acting))

    if prepared is not None:
        original = prepared.__call__

        def recording(self, eta, nu, command, obs, r_o, R_o, state, *, obstacle_velocities=None):
            out, nxt = original(self, eta, nu, command, obs, r_o, R_o, state, obstacle_velocities=obstacle_velocities)
            record((eta, nu, command, obs, r_o, R_o, self.hull, self.params, state, self.dt), obstacle_velocities, out)
            return out, nxt
        owner, attribute = prepared, "__call__"
    else:
        original = usv_swarm.loop.control_step

        def recording(*args, obstacle_velocities=None):
            out, nxt = original(*args, obstacle_velocities=obstacle_velocities)
            record(args, obstacle_velocities, out)
            return out, nxt
        owner, attribute = usv_swarm.loop, "control_step"

    setattr(owner, attribute, recording)
    try:
        run_inprocess(scenario, None, progress=False)
    finally:
        setattr(owner, attribute, original)
    chosen = set(range(0, len(seen), EVERY_STEP))
    acting = [k for k, (_, a) in enumerate(seen) if a and k not in chosen]
    chosen |= set(acting[:: max(1, len(acting) // ACTIVE_STEPS)][:ACTIVE_STEPS])
    moving = any(np.any(case.obstacle_velocities != 0.0) for case, _ in seen)
    return [dataclasses.replace(seen[k][0], from_moving_run=moving) for k in sorted(chosen)]


def random_controller(variant: str) -> ControllerParams:
    return {
        "default": ControllerParams(),
        "safety_off": ControllerParams(safety_filter="off"),
        "printed": ControllerParams.from_preset("paper-printed"),
        "printed_safety": ControllerParams.from_preset("paper-printed", safety_filter="braking_barrier"),
        "mixed": ControllerParams(gains="from_hull", sigma_normalisation="mean_square", tau_u_max_n=5e5),
    }[variant]


def random_case(n: int, m: int, seed: int, variant: str, moving: bool) -> Case:
    """A swarm at about one USV per 250 m^2 (several pairs inside R_r, a few inside r_r), obstacles among it."""
    rng = np.random.default_rng([n, m, seed, moving])
    params = random_controller(variant)
    side = np.sqrt(n * 250.0)
    eta = np.column_stack((rng.uniform(0, side, (n, 2)), rng.uniform(-4.0, 4.0, n)))
    nu = np.column_stack((rng.normal(2.0, 3.0, n), rng.normal(0, 0.6, n), rng.normal(0, 0.08, n)))
    obstacles = rng.uniform(-10.0, side + 10.0, (m, 2))
    r_o = rng.uniform(15.0, 30.0, m)
    R_o = r_o + rng.uniform(10.0, 30.0, m)
    velocities = rng.normal(0.0, 5.0, (m, 2)) if moving else np.zeros((m, 2))
    if variant == "mixed":
        otter = rng.random(n) < 0.5
        hull = HullModel(**{f: np.where(otter, OTTER[f], PAPER_HULL[f]) for f in HULL_FIELDS},
                         tau_u_max_n=np.where(otter, 239.364, 1e6), tau_r_max_nm=np.where(otter, 52.699, 1e9))
        nu[otter] *= 0.3
    else:
        hull = HullModel.uniform(n, **PAPER_HULL)
    centre = eta[:, :2].mean(axis=0) + rng.normal(0, 20.0, 2)
    command = TaskCommand(X_h=np.array([*centre, rng.uniform(20.0, 400.0)]), X_h_dot=rng.normal(0, 3.0, 3))
    state = FilterState(psi_a=wrap_angle(eta[:, 2] + rng.normal(0, 0.5, n)), psi_a_dot=rng.normal(0, 0.2, n))
    dt = float(rng.choice([0.01, 0.02, 0.05]))
    args = (eta, nu, command, obstacles, r_o, R_o, hull, params, state, dt)
    return Case(f"random n={n} m={m} seed={seed} {variant}{' ships' if moving else ''}", args, velocities)


def random_cases() -> list[Case]:
    cases = []
    for n, m, seeds in ((6, 3, 4), (40, 5, 2), (200, 12, 1)):
        for variant in ("default", "safety_off", "printed", "printed_safety", "mixed"):
            for moving in (False, True):
                cases += [random_case(n, m, seed, variant, moving) for seed in range(seeds)]
    return cases


def pack(cases: list[Case]) -> dict[str, np.ndarray]:
    """The arrays of one group (see the module docstring), cases in order."""
    table: list[str] = []
    cols: dict[str, list] = {}

    def add(key, value):
        cols.setdefault(key, []).append(np.asarray(value))

    for case in cases:
        eta, nu, command, obs, r_o, R_o, hull, params, state, dt = case.args
        out, nxt = case.run()
        text = params_json(params)
        if text not in table:
            table.append(text)
        for key, value in (("n", eta.shape[0]), ("m", obs.shape[0]), ("dt", dt), ("params", table.index(text)),
                           ("label", case.label), ("X_h", command.X_h), ("X_h_dot", command.X_h_dot),
                           ("e_h", out.e_h), ("X_s", out.X_s)):
            add(key, value)
        for key in PER_CASE_OUT:
            add(key, getattr(out, key))
        for key, value in (("eta", eta), ("nu", nu), ("psi_a", state.psi_a), ("psi_a_dot", state.psi_a_dot),
                           ("hull", hull_rows(hull)), ("next_psi_a", nxt.psi_a),
                           ("next_psi_a_dot", nxt.psi_a_dot), ("obstacles", np.reshape(obs, (-1, 2))),
                           ("obstacle_velocities", case.obstacle_velocities), ("r_o", r_o), ("R_o", R_o)):
            add(key, value)
        for key in PER_USV_OUT:
            add(key, getattr(out, key))
        add("flags", np.column_stack([getattr(out, key) for key in FLAGS_OUT]))
    per_case = {"n", "m", "dt", "params", "label", "X_h", "X_h_dot", "e_h", "X_s", *PER_CASE_OUT}
    arrays = {k: (np.stack(v) if k in per_case else np.concatenate(v)) for k, v in cols.items()}
    arrays["params_json"] = np.array(table)
    return arrays


def load_group(data, group: str) -> dict[str, np.ndarray]:
    prefix = group + "/"
    return {k[len(prefix):]: data[k] for k in data.files if k.startswith(prefix)}


def cases_of(group: dict[str, np.ndarray]):
    """(label, control_step arguments, obstacle velocities, recorded outputs) of each case of a group."""
    n_start = np.concatenate([[0], np.cumsum(group["n"])])
    m_start = np.concatenate([[0], np.cumsum(group["m"])])
    params = [params_from_json(str(t)) for t in group["params_json"]]
    for k, label in enumerate(group["label"]):
        u, o = slice(n_start[k], n_start[k + 1]), slice(m_start[k], m_start[k + 1])
        args = (group["eta"][u], group["nu"][u], TaskCommand(X_h=group["X_h"][k], X_h_dot=group["X_h_dot"][k]),
                group["obstacles"][o], group["r_o"][o], group["R_o"][o], hull_from_rows(group["hull"][u]),
                params[group["params"][k]],
                FilterState(psi_a=group["psi_a"][u], psi_a_dot=group["psi_a_dot"][u]), float(group["dt"][k]))
        expected = {key: group[key][u] for key in (*PER_USV_OUT, "next_psi_a", "next_psi_a_dot")}
        expected |= {key: group["flags"][u, c] for c, key in enumerate(FLAGS_OUT)}
        expected |= {key: group[key][k] for key in ("e_h", "X_s", *PER_CASE_OUT)}
        yield str(label), args, group["obstacle_velocities"][o], expected


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--moving", action="store_true", help="re-record the moving group only, keep static as it is")
    ap.add_argument("--root", type=Path, default=ROOT, help="the checkout whose controller is recorded")
    ap.add_argument("--out", type=Path, default=OUT, help="the file written (default: the test's)")
    args = ap.parse_args(argv)
    out = args.out
    cases = random_cases()
    for name in ("paper_sim1_static_obstacles", "paper_sim2_moving_obstacles"):
        for variant in ("as_file", "safety_off", "printed"):
            cases += sim_cases(name, variant)
            print(f"{name} {variant}: {len(cases)} cases so far", flush=True)
    groups = {g: [c for c in cases if c.group == g] for g in GROUPS}
    arrays = {}
    if args.moving:
        with np.load(OUT) as old:
            arrays |= {f"static/{k}": v for k, v in load_group(old, "static").items()}
    for g in GROUPS[1:] if args.moving else GROUPS:
        arrays |= {f"{g}/{k}": v for k, v in pack(groups[g]).items()}
    out.parent.mkdir(exist_ok=True)
    np.savez_compressed(out, **arrays)
    counts = ", ".join(f"{g} {len(groups[g])}" for g in GROUPS)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB) with {controller.__file__}: cases {counts}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
