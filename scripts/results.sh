#!/usr/bin/env bash
# Regenerates the Results tables of the README: protocols A, B and L of ../shared/BENCHMARK.md,
# both feature encodings, both noise presets, seed 0. Prints Markdown on stdout.
# Usage: scripts/results.sh [DATA_DIR]   (default $POSETRACK_DATA or ../shared/data)
set -euo pipefail
cd "$(dirname "$0")/.."
data="${1:-${POSETRACK_DATA:-../shared/data}}"
cargo build --release --quiet
out=$(mktemp -d)
for p in A B L; do
  for f in euler kinematic; do
    for n in ideal mems; do
      ./target/release/posetrack eval --protocol "$p" --data "$data" --features "$f" --noise "$n" --seed 0 --json \
        > "$out/$p-$f-$n.json"
    done
  done
done
python3 - "$out" <<'PY'
import json, sys, os
d = sys.argv[1]
print("| protocol | features | noise | trials | PDE median (manifold / d.i.) | PDE max (manifold / d.i.) | final error median m (manifold / d.i.) | ATE median m (manifold / d.i.) | manifold wins, final / cumulative |")
print("|---|---|---|---|---|---|---|---|---|")
for p in "ABL":
    for f in ("euler", "kinematic"):
        for n in ("ideal", "mems"):
            r = json.load(open(os.path.join(d, f"{p}-{f}-{n}.json")))
            s = r["summary"]; m = s["manifold"]; b = s["double_integration"]; t = s["trials"]
            print(f"| {p} | {f} | {n} | {t} | {m['median_pde_percent']:.1f} % / {b['median_pde_percent']:.1f} % "
                  f"| {m['max_pde_percent']:.1f} % / {b['max_pde_percent']:.1f} % "
                  f"| {m['median_final_error_m']:.3f} / {b['median_final_error_m']:.3f} "
                  f"| {m['median_ate_m']:.3f} / {b['median_ate_m']:.3f} "
                  f"| {s['manifold_wins_final_error']} / {s['manifold_wins_cumulative_error']} of {t} |")
PY
rm -rf "$out"
