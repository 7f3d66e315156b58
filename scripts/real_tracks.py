"""Plots the tracks of the real recordings and writes their figures (scripts/real-tracks runs it).

For each recording NAME in WORK: NAME.json (the imported session, raw orientations), NAME.cal.json
(its calibration), NAME.track.csv (posetrack track's output). Figures:
- duration: last minus first track time;
- path length: sum of horizontal steps of the track;
- standing: frames where every device turns slower than 0.5 rad/s (mean over +-0.1 s, the
  calibration's own rule), in runs of at least 1 s; drift while standing = horizontal path length
  inside those runs (a perfect tracker gives 0), and per second of standing;
- walking: the other frames; speed while walking = horizontal path length in them over their time;
- end to start: horizontal distance from the last position to the first (the Gait-Tracking walks
  are closed loops: x-io's own algorithm ends 82 mm from the start on short_walk, 421 mm on
  long_walk).
"""
import csv, json, math, sys
from pathlib import Path

import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def quats(session):
    out = []
    for f in session["frames"]:
        row = []
        for o in f["orientations"]:
            q = o.get("quat")
            if q is None:
                raise SystemExit("Euler sessions are not plotted")
            row.append(np.array(q) / np.linalg.norm(q))
        out.append(row)
    return np.array(out)  # frames x devices x 4


def angle_between(a, b):
    d = np.abs(np.sum(a * b, axis=-1)).clip(0, 1)
    return 2 * np.arccos(d)


def still_mask(t, q, limit=0.5, half=0.1, min_s=1.0):
    sp = angle_between(q[1:], q[:-1]).max(axis=1) / np.diff(t)
    n = len(t)
    still = np.zeros(n, bool)
    for i in range(n):
        m = (np.abs(t[:-1] - t[i]) <= half)
        still[i] = (sp[m].mean() if m.any() else 0) < limit
    # runs of at least min_s
    out = np.zeros(n, bool)
    i = 0
    while i < n:
        if still[i]:
            j = i
            while j + 1 < n and still[j + 1]:
                j += 1
            if t[j] - t[i] >= min_s:
                out[i:j + 1] = True
            i = j + 1
        else:
            i += 1
    return out


def read_track(p):
    rows = [l for l in open(p) if not l.startswith("#")]
    r = list(csv.DictReader(rows))
    t = np.array([float(x["t"]) for x in r])
    x = np.array([float(x["x"]) for x in r])
    y = np.array([float(x["y"]) for x in r])
    return t, x, y


def main():
    work, out = Path(sys.argv[1]), Path(sys.argv[2])
    names = sys.argv[3:]
    out.mkdir(parents=True, exist_ok=True)
    lines = [
        "# Tracks of the real recordings",
        "",
        "Made by `scripts/real-tracks` (import, calibrate, train on S16 for the device subset, track;",
        "then `scripts/real_tracks.py`). None of these recordings has ground truth: the figures are",
        "what a reader can check against the motion (standing should not move; a walk moves at about",
        "1-1.5 m/s). Standing = every device turning slower than 0.5 rad/s for at least 1 s.",
        "",
        "The grey dashed line in each plot is the same recording tracked without calibration (the",
        "sensors' own orientations fed to the model): the last column gives its path length.",
        "",
        "| recording | devices | calibration | duration (s) | path length (m) | walking (s) | speed walking (m/s) | standing (s) | drift standing (m) | drift (m/s) | end to start (m) | uncalibrated path (m) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    notes = []
    for name in names:
        s = json.load(open(work / f"{name}.json"))
        cal = json.load(open(work / f"{name}.cal.json"))
        t, x, y = read_track(work / f"{name}.track.csv")
        rt, rx, ry = read_track(work / f"{name}.raw.track.csv")
        raw_path = np.hypot(np.diff(rx), np.diff(ry)).sum()
        st = np.array([f["t"] for f in s["frames"]])
        q = quats(s)
        still = still_mask(st, q)
        # track frames are the session's frames (same times)
        still_t = np.interp(t, st, still.astype(float)) > 0.5
        step = np.hypot(np.diff(x), np.diff(y))
        dt = np.diff(t)
        both_still = still_t[1:] & still_t[:-1]
        walk = ~both_still
        dur = t[-1] - t[0]
        path = step.sum()
        t_walk, t_still = dt[walk].sum(), dt[both_still].sum()
        v_walk = step[walk].sum() / t_walk if t_walk > 0 else float("nan")
        drift = step[both_still].sum()
        refused = [f["message"] for f in cal["findings"] if f["severity"] == "error"]
        cal_state = "refused (forced)" if refused else f"heading from {cal['heading_from']}"
        lines.append(
            f"| {name} | {len(s['devices'])} | {cal_state} | {dur:.1f} | {path:.2f} | {t_walk:.1f} | "
            f"{v_walk:.2f} | {t_still:.1f} | {drift:.3f} | {drift / t_still if t_still else float('nan'):.4f} | "
            f"{math.hypot(x[-1] - x[0], y[-1] - y[0]):.2f} | {raw_path:.2f} |"
        )
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.6))
        a1.plot(-ry, rx, "--", lw=0.9, color="#999999", label="uncalibrated")
        a1.plot(-y, x, "-", lw=1.2, color="#1f5fa8", label="calibrated")
        a1.plot(-y[still_t], x[still_t], ".", ms=2, color="#c0392b", label="standing")
        a1.plot([-y[0]], [x[0]], "o", color="green", label="start")
        a1.set_aspect("equal", adjustable="datalim")
        a1.set_xlabel("east (m)")
        a1.set_ylabel("north (m)")
        a1.set_title(f"{name}: track ({path:.2f} m in {dur:.1f} s)")
        a1.legend(loc="best", fontsize=8)
        a1.grid(alpha=0.3)
        # Speed over 0.5 s windows (a frame-to-frame speed is mostly the gait's oscillation).
        w = max(1, int(round(0.5 / np.median(dt))))
        sp = np.array([np.hypot(x[min(i + w, len(x) - 1)] - x[max(i - w, 0)], y[min(i + w, len(y) - 1)] - y[max(i - w, 0)])
                       / (t[min(i + w, len(t) - 1)] - t[max(i - w, 0)]) for i in range(len(t))])
        a2.plot(t, sp, lw=0.8, color="#1f5fa8")
        a2.fill_between(t, 0, sp.max() * 1.05 if len(sp) else 1, where=still_t, color="#c0392b", alpha=0.15,
                        label="standing")
        a2.set_xlabel("time (s)")
        a2.set_ylabel("horizontal speed over 1 s (m/s)")
        a2.set_title(f"speed walking {v_walk:.2f} m/s, drift standing {drift:.3f} m")
        a2.legend(loc="best", fontsize=8)
        a2.grid(alpha=0.3)
        if refused:
            fig.suptitle("calibration refused: " + refused[0][:110] + "...", fontsize=8, color="#c0392b")
        fig.tight_layout()
        fig.savefig(out / f"{name}.png", dpi=110)
        plt.close(fig)
        for r in refused:
            notes.append(f"- {name}: calibration refused: {r}")
    if notes:
        lines += ["", "Refused calibrations (tracked anyway with `posetrack calibrate --force`, to show the result):", ""] + notes
    (out.parent / "real-tracks.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
