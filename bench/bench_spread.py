"""The RMS radius n USVs hold on simulation 1's course, asked through `[operator] rms_radius_m`.

    python bench/bench_spread.py                  # n = 6, 12, 24, 48, both normalisations, 80 s
    python bench/bench_spread.py --n 6 12 --duration-s 40
    python bench/bench_spread.py --centre-feedback pseudo_inverse transpose

For each n the commanded RMS radius is sqrt(80 n) m, what the paper's sigma_d = 80 m^2 asks of
n USVs (Eq. 5: RMS radius = sqrt(n sigma)). Each run is `usv_swarm.study.spread.sim1_course_with_n`
in process on the hull FMU. "achieved" is the mean RMS distance from the centre over the second
half of the run; "predicted" is where the sigma loop settles with no barrier acting: the squared
RMS radius R^2 + k3 n^4 / 2 (printed) or R^2 + k3 n^2 / 2 (mean_square). The separation and
clearance figures are those of metrics.json; "centre rows" is `[controller] centre_feedback`, the
default's unless --centre-feedback names others. Prints a Markdown table (docs/paper-reproduction.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import itertools
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from controller import CentreFeedback, ControllerParams  # noqa: E402
from usv_swarm.study.spread import paper_rms_radius_m, settled_rms_radius, sim1_course_with_n  # noqa: E402

#: The squared RMS radius the dispersion field adds at rest, k3 times this power of n (docs/paper-reproduction.md).
_OFFSET_POWER = {"printed": 4, "mean_square": 2}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[6, 12, 24, 48], help="fleet sizes (default 6 12 24 48)")
    ap.add_argument("--duration-s", type=float, default=80.0, help="run length [s] (default 80, the paper's)")
    ap.add_argument("--centre-feedback", nargs="+", choices=[c.value for c in CentreFeedback],
                    default=[ControllerParams().centre_feedback.value],
                    help="[controller] centre_feedback values to run (default: the default's)")
    args = ap.parse_args()
    print(f"bench_spread.py, {datetime.date.today().isoformat()}, sim 1 course, {args.duration_s:g} s, "
          f"achieved = mean over t >= {args.duration_s / 2:g} s\n")
    print("| n | form | centre rows | commanded [m] | predicted [m] | achieved [m] | achieved / commanded | min separation [m] "
          "| steps < r_r | steps < r_o | centre RMS after 20 s [m] | wall [s] |")
    print("|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for n in args.n:
        commanded = paper_rms_radius_m(n)
        for form, centre in itertools.product(_OFFSET_POWER, args.centre_feedback):
            power = _OFFSET_POWER[form]
            scenario = sim1_course_with_n(n, commanded, sigma_normalisation=form, duration_s=args.duration_s)
            scenario = dataclasses.replace(
                scenario, controller=dataclasses.replace(scenario.controller, centre_feedback=centre))
            predicted = math.sqrt(commanded**2 + scenario.controller.k3 * n**power / 2)
            started = time.perf_counter()
            achieved, m = settled_rms_radius(scenario, args.duration_s / 2)
            print(f"| {n} | {form} | {centre} | {commanded:.1f} | {predicted:.1f} | {achieved:.1f} "
                  f"| {achieved / commanded:.3f} "
                  f"| {m['min_separation_m']:.1f} | {m['separation_violations']} | {m['clearance_violations']} "
                  f"| {m['tracking_error_rms_after_20s_m']:.1f} | {time.perf_counter() - started:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
