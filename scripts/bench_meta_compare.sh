#!/usr/bin/env bash
# `furrow bench meta --compare` beside the PyTorch anchor's time for the same configuration,
# in alternating rounds (the host's speed drifts): per round furrow's both orders, then
# maml_step.py's first and second order.
#
#   scripts/bench_meta_compare.sh [OUT_DIR]
#
# ROUNDS (default 5), H, W, WIDTH, K, STEPS (128, 160, 64, 5, 3), FURROW_ANCHORS (default
# ../shared/anchors/pytorch), PY (default ~/.cache/furrow-anchor-venv/bin/python).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-bench-out/meta-compare}
ROUNDS=${ROUNDS:-5} H=${H:-128} W=${W:-160} WIDTH=${WIDTH:-64} K=${K:-5} STEPS=${STEPS:-3}
anchors=${FURROW_ANCHORS:-../shared/anchors/pytorch}
PY=${PY:-$HOME/.cache/furrow-anchor-venv/bin/python}
[ -f "$anchors/maml_step.py" ] || { echo "no $anchors/maml_step.py" >&2; exit 1; }
mkdir -p "$out"
: > "$out/furrow.jsonl"; : > "$out/torch.jsonl"
for r in $(seq 1 "$ROUNDS"); do
    target/release/furrow bench meta --compare --h "$H" --w "$W" --width "$WIDTH" --k "$K" \
        --steps "$STEPS" --iters 2 2> "$out/table-$r.md" | sed "s/^{/{\"round\":$r,/" >> "$out/furrow.jsonl"
    for o in 1 2; do
        "$PY" "$anchors/maml_step.py" --h "$H" --w "$W" --k "$K" --steps "$STEPS" --order "$o" \
            --iters 2 --threads 2 | sed "s/^{/{\"round\":$r,/" >> "$out/torch.jsonl"
    done
    echo "round $r done" >&2
done
python3 - "$out" <<'EOF'
import json, sys, statistics, os
out = sys.argv[1]
f = [json.loads(l) for l in open(os.path.join(out, "furrow.jsonl"))]
t = [json.loads(l) for l in open(os.path.join(out, "torch.jsonl"))]
def med(rows, order, key):
    v = [r[key] for r in rows if r.get("order") == order and r.get(key) is not None]
    return statistics.median(v), min(v), max(v)
print("| order | furrow s (median, range) | PyTorch s (median, range) | furrow peak RSS MiB | PyTorch peak RSS MiB |")
print("|---|---:|---:|---:|---:|")
for o in (1, 2):
    fm = med([r for r in f if r["op"] == "meta_gradient"], o, "median_s")
    tm = med(t, o, "median_s")
    fr = med([r for r in f if r["op"] == "meta_gradient"], o, "peak_rss_mib")
    tr = med(t, o, "peak_rss_mib")
    print(f"| {o} | {fm[0]:.2f} ({fm[1]:.2f}-{fm[2]:.2f}) | {tm[0]:.2f} ({tm[1]:.2f}-{tm[2]:.2f}) | {fr[0]:.0f} | {tr[0]:.0f} |")
groups = {}
for r in f:
    if r["op"] == "order_compare":
        groups.setdefault(r["group"], []).append((r["cosine"], r["norm_ratio_first_over_second"]))
print()
print("| group | cosine(1st, 2nd) | norm 1st / 2nd |")
print("|---|---:|---:|")
for g, v in groups.items():
    print(f"| {g} | {v[0][0]:.4f} | {v[0][1]:.4f} |")
EOF
echo "CPU: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores, $(date -u +%Y-%m-%dT%H:%MZ)"
