#!/usr/bin/env bash
# The live bench (benches/live.rs) against 1, 2 and 3 replicas on PostgreSQL and NATS, beside one
# process on SQLite (issue 12, BENCHMARKS.md "Replicas"). Every run is a fresh database with N
# API-trained subjects; reports go to target/live/replicas-<label>.json.
# Usage: scripts/bench-replicas.sh [GATEWAYS] [BATCH] [DURATION_S] [LABEL]
#   defaults 1000 gateways, 10-sample batches, 40 s (the first 10 s not measured).
# Needs PostgreSQL and NATS (scripts/services starts them) and POSETRACK_DATA or ../shared/data.
set -euo pipefail
cd "$(dirname "$0")/.."
gw="${1:-1000}" batch="${2:-10}" dur="${3:-40}" label="${4:-n$gw-b$batch}"
pg="${POSETRACK_PG_BASE:-postgres://postgres@127.0.0.1:5432}"
nats="${POSETRACK_NATS:-nats://127.0.0.1:4222}"
ulimit -n 8192 2>/dev/null || true
bench() { # name, then bench options
  local name="$1"; shift
  cargo bench --locked --bench live -- --gateways "$gw" --rate-hz 100 --batch "$batch" \
    --duration-s "$dur" --warmup-s 10 --rounds 1 --target posetrack \
    --out "target/live/replicas-$label-$name.json" "$@"
}
runs="${RUNS:-sqlite pg-x1 pg-nats-x1 pg-nats-x2 pg-nats-x3}"   # RUNS="pg-nats-x2" for one
for r in $runs; do
  case "$r" in
    sqlite) bench sqlite ;;
    pg-x1) bench pg-x1 --pg "$pg" ;;
    pg-nats-x*) bench "$r" --pg "$pg" --nats "$nats" --replicas "${r#pg-nats-x}" ;;
    *) echo "unknown run $r" >&2; exit 2 ;;
  esac
done
python3 - "$label" <<'PY'
import json, sys
label = sys.argv[1]
print("| run | offered/s | answered/s | shed/s | p50 / p95 / p99 / max ms | replicas CPU % | µs/sample | PG+NATS CPU % | µs/sample | generator % | idle % |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
for name in ["sqlite", "pg-x1", "pg-nats-x1", "pg-nats-x2", "pg-nats-x3"]:
    try:
        r = json.load(open(f"target/live/replicas-{label}-{name}.json"))["runs"][0]
    except Exception as e:
        print(f"| {name} | failed: {e} |"); continue
    l = r["latency_send_to_reply_ms"]
    d = r["durability"]
    print(f"| {name} | {r['offered_per_s']:,.0f} | {r['answered_per_s']:,.0f} | {r['shed_per_s']:,.0f} | "
          f"{l['p50_ms']:.2f} / {l['p95_ms']:.2f} / {l['p99_ms']:.2f} / {l['max_ms']:.1f} | {r['server_cpu_pct']:.0f} | "
          f"{r['server_cpu_us_per_answered_sample']:.1f} | {r['backing_cpu_pct']:.0f} | "
          f"{r['backing_cpu_us_per_answered_sample']:.1f} | {r['generator_cpu_pct']:.0f} | {r['machine_idle_pct']:.0f} |"
          f" missing {d.get('missing')} dup {d.get('duplicated')}")
PY
