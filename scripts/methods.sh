#!/usr/bin/env bash
# Regenerates the README's methods table (issue 11): protocols A, B and L of ../shared/BENCHMARK.md
# with the mems preset, every method (manifold, contact, hybrid) and both feature encodings, plus
# protocol L under the field preset (sync and calibration on), seed 0. Prints Markdown on stdout.
# Usage: scripts/methods.sh [DATA_DIR]   (default $POSETRACK_DATA or ../shared/data)
# Each row is: cargo run --release -- eval --protocol P --method M --features F --noise N --seed 0 --json
set -euo pipefail
cd "$(dirname "$0")/.."
data="${1:-${POSETRACK_DATA:-../shared/data}}"
[ -n "${POSETRACK_NO_BUILD:-}" ] || cargo build --release --quiet
out="${METHODS_OUT:-$(mktemp -d)}"
mkdir -p "$out"
run() { # protocol method features noise
  ./target/release/posetrack eval --protocol "$1" --data "$data" --method "$2" --features "$3" --noise "$4" \
    --seed 0 --json > "$out/$1-$2-$3-$4.json"
}
for p in A B L; do for m in manifold contact hybrid; do for f in euler kinematic; do run "$p" "$m" "$f" mems; done; done; done
for m in manifold contact hybrid; do run L "$m" euler field; done
python3 - "$out" <<'PY'
import json, sys, os
d = sys.argv[1]
print("| protocol | noise | method | features | PDE median | PDE max | final error median m | beats the paper's manifold (final error) | within 1 / 2 sigma | novelty vs step error r |")
print("|---|---|---|---|---|---|---|---|---|---|")
rows = [(p, "mems", m, f) for p in "ABL" for m in ("manifold", "contact", "hybrid") for f in ("euler", "kinematic")]
rows += [("L", "field", m, "euler") for m in ("manifold", "contact", "hybrid")]
for p, n, m, f in rows:
    r = json.load(open(os.path.join(d, f"{p}-{m}-{f}-{n}.json")))
    base = json.load(open(os.path.join(d, f"{p}-manifold-{f}-{n}.json")))
    s = r["summary"]["manifold"]; u = r["uncertainty"]
    wins = sum(a["manifold"]["final_error_m"] < b["manifold"]["final_error_m"]
               for a, b in zip(r["trials"], base["trials"]))
    beat = "-" if m == "manifold" else f"{wins} of {len(r['trials'])}"
    print(f"| {p} | {n} | {m} | {f} | {s['median_pde_percent']:.2f} % | {s['max_pde_percent']:.2f} % "
          f"| {s['median_final_error_m']:.3f} | {beat} "
          f"| {100*u['within_1_sigma']:.0f} / {100*u['within_2_sigma']:.0f} % | {u['novelty_step_error_correlation']:.2f} |")
PY
