"""Plots manifold vs contact vs hybrid on long walks, as the paper's figures 6-8 (scripts/method-plots
runs it).

Usage: method_plots.py CURVES OUT WALK...

CURVES holds one directory per method (manifold, contact, hybrid), each written by
`posetrack eval --protocol L --features euler --noise mems --seed 0 --method M --curves DIR`:
- WALK_error.csv: t, manifold_cumulative_error_m (the model's running cumulative error C_t,
  whatever its method), double_integration_cumulative_error_m;
- WALK_trajectory.csv: t, true_x/y/z, manifold_x/y/z (the model's estimate), double_integration_x/y/z.

Writes OUT/WALK_cumulative_error.png and OUT/WALK_trajectory.png per walk, and prints one line of
figures per walk and method (read from the CSVs): duration, distance walked (horizontal, truth),
final cumulative error C, final horizontal error F and F as a percent of the distance (PDE).
"""
import csv
import math
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

# (method, label, colour, line style): contact and hybrid nearly coincide, hence the dashes.
METHODS = [
    ("manifold", "manifold (paper)", "tab:blue", "-"),
    ("contact", "contact odometry", "tab:orange", "-"),
    ("hybrid", "hybrid", "tab:green", (0, (4, 3))),
]


def read_csv(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise SystemExit(f"{path}: no rows")
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def load(curves, method, walk):
    err = read_csv(curves / method / f"{walk}_error.csv")
    traj = read_csv(curves / method / f"{walk}_trajectory.csv")
    if len(err["t"]) != len(traj["t"]) or not np.array_equal(err["t"], traj["t"]):
        raise SystemExit(f"{method}/{walk}: error and trajectory times differ")
    return err, traj


def figures(err, traj):
    t = traj["t"]
    dx = np.diff(traj["true_x"])
    dy = np.diff(traj["true_y"])
    distance = float(np.sum(np.hypot(dx, dy)))
    final = math.hypot(
        traj["manifold_x"][-1] - traj["true_x"][-1],
        traj["manifold_y"][-1] - traj["true_y"][-1],
    )
    return {
        "duration_s": float(t[-1] - t[0]),
        "distance_m": distance,
        "cumulative_m": float(err["manifold_cumulative_error_m"][-1]),
        "final_m": final,
        "pde_percent": 100.0 * final / distance,
        "di_cumulative_m": float(err["double_integration_cumulative_error_m"][-1]),
    }


def plot_walk(curves, out, walk):
    data = {m: load(curves, m, walk) for m, *_ in METHODS}
    # The truth is the same in every method's file; check, then take the manifold's.
    truth = data["manifold"][1]
    for m, *_ in METHODS:
        tr = data[m][1]
        for k in ("t", "true_x", "true_y"):
            if not np.array_equal(tr[k], truth[k]):
                raise SystemExit(f"{walk}: {m}'s {k} differs from the manifold's")

    # Cumulative error over time (paper fig. 6 and 8), log axis: the methods differ less than the
    # baseline, which is drawn too (grey, dashed) for scale.
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for m, label, colour, ls in METHODS:
        c = data[m][0]["manifold_cumulative_error_m"]
        ax.plot(data[m][0]["t"], c, color=colour, ls=ls, lw=1.6, label=f"{label}: C = {c[-1]:.1f} m")
    di = data["manifold"][0]
    c = di["double_integration_cumulative_error_m"]
    ax.plot(di["t"], c, color="0.5", ls=":", lw=1.4,
            label=f"double integration (baseline): C = {c[-1]:.0f} m")
    ax.set_yscale("log")
    ax.set_ylim(bottom=1e-2)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("cumulative translation error C_t (m, log)")
    ax.set_title(f"{walk}: cumulative error (protocol L, euler, mems, seed 0)", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(out / f"{walk}_cumulative_error.png", dpi=120)
    plt.close(fig)

    # Trajectories, top view (paper fig. 7). The baseline is left out: it leaves by hundreds of
    # metres and would shrink the walk to a dot.
    fig, ax = plt.subplots(figsize=(7, 7.6))
    ax.plot(truth["true_x"], truth["true_y"], color="black", lw=2.4, label="truth (mocap)", zorder=1)
    for m, label, colour, ls in METHODS:
        tr = data[m][1]
        f = figures(*data[m])
        ax.plot(tr["manifold_x"], tr["manifold_y"], color=colour, ls=ls, lw=1.2, zorder=2,
                label=f"{label}: final error {f['final_m']:.2f} m")
        ax.plot(tr["manifold_x"][-1], tr["manifold_y"][-1], "s", color=colour, ms=8, mec="black",
                zorder=5)
    ax.plot(truth["true_x"][0], truth["true_y"][0], "o", color="white", mec="black", mew=2, ms=11,
            label="start (all estimates start at the truth)", zorder=6)
    ax.plot(truth["true_x"][-1], truth["true_y"][-1], "X", color="black", mec="white", ms=12,
            label="true end (squares: the estimates' ends)", zorder=6)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{walk}: top view (protocol L, euler, mems, seed 0)", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=2)
    fig.tight_layout()
    fig.savefig(out / f"{walk}_trajectory.png", dpi=120)
    plt.close(fig)

    return {m: figures(*data[m]) for m, *_ in METHODS}


def main():
    if len(sys.argv) < 4:
        raise SystemExit(__doc__)
    curves, out = Path(sys.argv[1]), Path(sys.argv[2])
    out.mkdir(parents=True, exist_ok=True)
    print("walk\tmethod\tduration_s\tdistance_m\tcumulative_error_m\tfinal_error_m\tpde_percent"
          "\tdouble_integration_cumulative_error_m")
    for walk in sys.argv[3:]:
        for m, f in plot_walk(curves, out, walk).items():
            print(f"{walk}\t{m}\t{f['duration_s']:.2f}\t{f['distance_m']:.2f}\t{f['cumulative_m']:.3f}"
                  f"\t{f['final_m']:.3f}\t{f['pde_percent']:.2f}\t{f['di_cumulative_m']:.1f}")


if __name__ == "__main__":
    main()
