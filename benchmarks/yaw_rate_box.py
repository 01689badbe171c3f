"""Where the lagging SPSA starts come from: the initial yaw rate r0's box.

The model has no yaw moment and ``Ixx = Iyy``, so the yaw rate is conserved and ``r0`` is a
spin for the whole descent. This runs the stated-budget study (Spall's calibration, target
step 0.1, A = 100, 1000 iterations) from the same 16 random starts with r0's box at the default
half-width 0.3 rad/s and narrower (every start begins at r0 = 0), and reports the inliers' cost over the realised noise floor
``H(theta_true)`` (the other parameters' boxes unchanged).

Usage: ``python benchmarks/yaw_rate_box.py [--quick]`` -> ``results/yaw_rate_box.{json,md}``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RESULTS_DIR, machine_info, write_results  # noqa: E402

import parasim_jax as ps  # noqa: E402

DATA = Path(__file__).resolve().parents[1] / "data" / "synthetic_g12.csv"
BOUNDS = (0.3, 0.05, 0.02)  # rad/s; 0.3 is paper_parameters' default for all three rates


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="4 starts, 40 iterations")
    ap.add_argument("--out", type=Path, default=RESULTS_DIR)
    args = ap.parse_args()
    n_starts, n_iter = (4, 40) if args.quick else (16, 1000)
    data = ps.read_flight_data(DATA)
    truth = ps.read_truth(DATA.with_suffix(".truth.json"))
    known = {**truth["params"], **truth["y0"]}
    cfg = ps.StudyConfig(n_starts=n_starts, n_iterations=n_iter, chunk_size=100 if not args.quick else 20,
                         calibrate=True, target_step=0.1, A=100.0, seed=0)
    runs = []
    for b in BOUNDS:
        res = ps.run_study(data, cfg, space=ps.paper_parameters(data, yaw_rate_bound=b), progress=False)
        if not runs:  # H(theta_true): the boxes differ, the cost does not
            realised = float(res.cost(res.space.vector(known)))
        ratio = res.final_cost / realised
        inl = ratio[res.inliers]
        r0 = res.theta[:, res.space.index("r0")]
        runs.append({
            "r0_half_width_rad_s": b, "realised_floor": realised, "ratios_sorted": np.sort(ratio).round(4).tolist(),
            "n_inliers": int(res.inliers.sum()), "inliers_within_10_percent": int(np.sum(inl < 1.10)),
            "max_inlier_ratio": float(inl.max()), "median_inlier_ratio": float(np.median(inl)),
            "max_abs_r0_estimate": float(np.max(np.abs(r0))), "wall_s": res.wall_s,
        })
        print(b, runs[-1]["ratios_sorted"], flush=True)
    res = {"machine": machine_info(), "config": {"n_starts": n_starts, "n_iterations": n_iter, "seed": 0,
                                                 "calibrate": True, "target_step": 0.1, "A": 100.0},
           "runs": runs}
    lines = [
        "# Lagging starts and the initial yaw rate's box",
        "",
        f"{n_starts} starts x {n_iter} iterations (calibrated, target step 0.1, A = 100, seed 0) on "
        f"`{DATA.name}`; cost over the realised floor H(theta_true) = {runs[0]['realised_floor']:.4f}. "
        "Only r0's box changes; the same starts in every run (theta_1..7 random, the initial states at "
        "their nominal values, so r0 = 0 at the start).",
        "",
        "| r0 box [rad/s] | inliers within 10 % | median inlier | max inlier | max abs r0 estimate [rad/s] | wall [s] |",
        "|---|---|---|---|---|---|",
    ]
    for r in runs:
        lines.append(f"| +-{r['r0_half_width_rad_s']:g} | {r['inliers_within_10_percent']} / {r['n_inliers']} | "
                     f"{r['median_inlier_ratio']:.3f} | {r['max_inlier_ratio']:.3f} | {r['max_abs_r0_estimate']:.3f} | "
                     f"{r['wall_s']:.0f} |")
    write_results(args.out, "yaw_rate_box", res, "\n".join(lines) + "\n", args.quick)


if __name__ == "__main__":
    main()
