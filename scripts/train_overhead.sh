#!/usr/bin/env bash
# The cost of a `furrow train` episode against `furrow bench maml`'s meta-iteration of the same
# configuration (second order, one task, LSLR, all-step query losses), in alternating pairs, and
# the peak RSS of a long run at episode 10 against the last episode.
#
#   scripts/train_overhead.sh [DATA_DIR] [OUT_DIR]
#
# PAIRS (default 5), EPISODES (per timing run, default 12), LONG (episodes of the memory run,
# default 1000), H, W, WIDTH (default 96, 128, 16) set the sizes.
set -euo pipefail
cd "$(dirname "$0")/.."
data=${1:-${FURROW_CACHE:-$HOME/.cache/furrow}/synth-seed0-320x224-20perday-58days-ss2}
out=${2:-bench-out/train-overhead}
PAIRS=${PAIRS:-5} EPISODES=${EPISODES:-12} LONG=${LONG:-1000}
H=${H:-96} W=${W:-128} WIDTH=${WIDTH:-16}
bin=target/release/furrow
mkdir -p "$out"
common=(--method maml++ --preset quick --split early --data "$data" --input "${H}x${W}"
        --width "$WIDTH" --k 5 --steps 3 --meta-batch 1 --first-order-fraction 0 --force)
echo "pair,train_episode_s,bench_iteration_s,ratio" > "$out/pairs.csv"
for p in $(seq 1 "$PAIRS"); do
    FURROW_PLAIN_PROGRESS=1 $bin train "${common[@]}" --episodes "$EPISODES" \
        --val-every 100000 --out "$out/run" > /dev/null 2>&1
    # Per-episode seconds from metrics.csv, rows 2 .. EPISODES-1 (the first warms up, the last
    # validates).
    t=$(python3 - "$out/run/metrics.csv" <<'EOF'
import csv, sys, statistics
rows = list(csv.DictReader(open(sys.argv[1])))
s = [float(r["seconds"]) for r in rows]
d = [b - a for a, b in zip(s[:-1], s[1:])][1:-1]
print(statistics.median(d))
EOF
)
    b=$($bin bench maml --h "$H" --w "$W" --width "$WIDTH" --k 5 --steps 3 --tasks 1 \
        --iters $((EPISODES - 2)) | python3 -c 'import json,sys; print(json.loads(sys.stdin.readline())["median_s"])')
    r=$(python3 -c "print($t / $b)")
    echo "$p,$t,$b,$r" | tee -a "$out/pairs.csv"
done
python3 - "$out/pairs.csv" <<'EOF'
import csv, sys, statistics
r = [float(x["ratio"]) for x in csv.DictReader(open(sys.argv[1]))]
print(f"train episode / bench iteration: median {statistics.median(r):.3f} over {len(r)} pairs ({min(r):.3f}-{max(r):.3f})")
EOF
FURROW_PLAIN_PROGRESS=1 $bin train "${common[@]}" --episodes "$LONG" --val-every 100000 \
    --out "$out/long" > /dev/null 2>&1
python3 - "$out/long/metrics.csv" <<'EOF'
import csv, sys
rows = list(csv.DictReader(open(sys.argv[1])))
a, b = float(rows[9]["peak_rss_mib"]), float(rows[-2]["peak_rss_mib"])
print(f"peak RSS after episode 10: {a:.1f} MiB, after episode {rows[-2]['episode']}: {b:.1f} MiB ({100 * (b / a - 1):+.1f} %)")
EOF
echo "CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores"
