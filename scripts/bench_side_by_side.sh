#!/usr/bin/env bash
# furrow against PyTorch on the same machine in one run: kernels and the full forward pass.
# Usage: scripts/bench_side_by_side.sh [OUT_DIR]   (needs the anchor venv, see scripts/README.md)
# Run on a quiet machine: nothing else compiling. Writes the JSONL files (per round and merged)
# and the tables. ROUNDS=3 by default (kernels only).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-bench-out}
py=${FURROW_TORCH_PY:-$HOME/.cache/furrow-anchor-venv/bin/python}
mkdir -p "$out"
cargo build --release -q
furrow=target/release/furrow
{ echo "date: $(date -u +%FT%TZ)"; lscpu | grep -E 'Model name|^CPU\(s\)'; "$py" -c 'import torch; print("torch", torch.__version__)'; } > "$out/machine.txt"
# Kernels: ROUNDS alternating rounds (torch, furrow, torch, ...), each side's rows merged by the
# smallest median (scripts/best_of.py), so a burst of load elsewhere does not decide a row.
rounds=${ROUNDS:-3}
for r in $(seq "$rounds"); do
  "$py" scripts/torch_kernels_bench.py --threads 2 > "$out/torch_kernels.r$r.jsonl"
  RAYON_NUM_THREADS=2 "$furrow" bench kernels > "$out/furrow_kernels.r$r.jsonl"
done
python3 scripts/best_of.py "$out"/torch_kernels.r*.jsonl > "$out/torch_kernels.jsonl"
python3 scripts/best_of.py "$out"/furrow_kernels.r*.jsonl > "$out/furrow_kernels.jsonl"
"$py" scripts/torch_forward_bench.py --threads 2 > "$out/torch_forward.jsonl"
RAYON_NUM_THREADS=2 "$furrow" bench forward > "$out/furrow_forward.jsonl"
# One MAML++ meta-iteration (LSLR, MSL, Adam), 128x160, k 5, 3 steps, 1 task: second and first order.
: > "$out/torch_maml.jsonl"; : > "$out/furrow_maml.jsonl"
for order in 2 1; do
  "$py" /work/shared/anchors/pytorch/maml_step.py --h 128 --w 160 --k 5 --steps 3 --tasks 1 --order $order --threads 2 --iters 3 >> "$out/torch_maml.jsonl" || true
  RAYON_NUM_THREADS=2 "$furrow" bench maml --h 128 --w 160 --k 5 --steps 3 --tasks 1 --order $order --iters 3 >> "$out/furrow_maml.jsonl"
done
python3 - "$out" > "$out/maml.md" <<'PY'
import json, sys
d = sys.argv[1]
t = [json.loads(l) for l in open(f"{d}/torch_maml.jsonl")]
f = [json.loads(l) for l in open(f"{d}/furrow_maml.jsonl")]
print("| MAML++ iteration | torch median s | furrow median s | furrow/torch | torch peak RSS MiB | furrow peak RSS MiB |")
print("|---|---:|---:|---:|---:|---:|")
for a in t:
    b = next((x for x in f if x["order"] == a["order"]), None)
    if b:
        print(f"| 5x3x{a['h']}x{a['w']}, 3 steps, order {a['order']} | {a['median_s']:.2f} | {b['median_s']:.2f} | {b['median_s']/a['median_s']:.2f} | {a['peak_rss_mib']} | {b['peak_rss_mib']:.0f} |")
PY
python3 scripts/compare.py "$out/torch_kernels.jsonl" "$out/furrow_kernels.jsonl" > "$out/kernels.md"
python3 scripts/compare.py "$out/torch_forward.jsonl" "$out/furrow_forward.jsonl" > "$out/forward.md"
cat "$out/machine.txt" "$out/kernels.md" "$out/forward.md" "$out/maml.md"
