#!/usr/bin/env bash
# furrow against PyTorch on the same machine in one run: kernels and the full forward pass.
# Usage: scripts/bench_side_by_side.sh [OUT_DIR]   (needs the anchor venv, see scripts/README.md)
# Run on a quiet machine: nothing else compiling. Writes the JSONL files (per round and merged)
# and the tables into OUT_DIR (default bench-out/, ignored by git; docs/benchmarks.md says how
# to publish a run into docs/bench/<cpu-kind>/). ROUNDS=3 by default.
# FURROW_TORCH_PY: the venv's python (default ~/.cache/furrow-anchor-venv/bin/python).
# FURROW_ANCHORS: the PyTorch anchors' folder (default ../shared/anchors/pytorch, from the
# repository root).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-bench-out}
py=${FURROW_TORCH_PY:-$HOME/.cache/furrow-anchor-venv/bin/python}
anchors=${FURROW_ANCHORS:-../shared/anchors/pytorch}
[ -f "$anchors/maml_step.py" ] || { echo "$anchors/maml_step.py not found: set FURROW_ANCHORS to the PyTorch anchors folder" >&2; exit 1; }
mkdir -p "$out"
cargo build --release -q
furrow=target/release/furrow
{ echo "date: $(date -u +%FT%TZ)"; lscpu | grep -E 'Model name|^CPU\(s\)'; "$py" -c 'import torch; print("torch", torch.__version__)'; } > "$out/machine.txt"
# Every part runs in ROUNDS rounds, and each side keeps its smallest median per row
# (scripts/best_of.py), so a burst of load elsewhere does not decide a row. The kernels are
# measured shape by shape, torch and furrow in alternation (scripts/bench_kernels_interleaved.py),
# so both sides of a row run seconds apart; KERNELS=suites alternates whole suites instead (torch,
# furrow, torch, ...: the two sides of a row minutes apart). SKIP_KERNELS=1 keeps the kernel
# rounds already in OUT_DIR (re-runs forward and MAML only).
rounds=${ROUNDS:-3}
# The machine's fp32 ceiling as the anchors' README defines it (PyTorch's sgemm at 2048x2048 on
# 2 threads), and furrow's register-only FMA loop, before the run and after it: the issue's
# target for the 3x3 rows is 60 % of it.
ceiling() {
  "$py" scripts/fp32_ceiling.py --threads 2 >> "$out/ceiling.jsonl"
  cargo run --release -q -p furrow-kernels --example fma_peak 2>/dev/null | tail -1 | sed "s/^/fma_peak $1: /" >> "$out/machine.txt"
}
: > "$out/ceiling.jsonl"
ceiling before
if [ "${SKIP_KERNELS:-0}" != 1 ]; then
  if [ "${KERNELS:-interleaved}" = suites ]; then
    for r in $(seq "$rounds"); do
      "$py" scripts/torch_kernels_bench.py --threads 2 > "$out/torch_kernels.r$r.jsonl"
      RAYON_NUM_THREADS=2 "$furrow" bench kernels > "$out/furrow_kernels.r$r.jsonl"
    done
  else
    "$py" scripts/bench_kernels_interleaved.py --furrow "$furrow" --out "$out" --rounds "$rounds" --threads 2
  fi
  python3 scripts/best_of.py "$out"/torch_kernels.r*.jsonl > "$out/torch_kernels.jsonl"
  python3 scripts/best_of.py "$out"/furrow_kernels.r*.jsonl > "$out/furrow_kernels.jsonl"
fi
# Forward pass (each config in a fresh process) and one MAML++ meta-iteration (LSLR, MSL, Adam;
# 128x160, k 5, 3 steps, 1 task; second and first order), in alternating rounds.
for r in $(seq "$rounds"); do
  "$py" scripts/torch_forward_bench.py --threads 2 > "$out/torch_forward.r$r.jsonl"
  RAYON_NUM_THREADS=2 "$furrow" bench forward > "$out/furrow_forward.r$r.jsonl"
  : > "$out/torch_maml.r$r.jsonl"; : > "$out/furrow_maml.r$r.jsonl"
  for order in 2 1; do
    "$py" "$anchors/maml_step.py" --h 128 --w 160 --k 5 --steps 3 --tasks 1 --order $order --threads 2 --iters 3 >> "$out/torch_maml.r$r.jsonl" || true
    RAYON_NUM_THREADS=2 "$furrow" bench maml --h 128 --w 160 --k 5 --steps 3 --tasks 1 --order $order --iters 3 >> "$out/furrow_maml.r$r.jsonl"
  done
done
python3 scripts/best_of.py "$out"/torch_forward.r*.jsonl > "$out/torch_forward.jsonl"
python3 scripts/best_of.py "$out"/furrow_forward.r*.jsonl > "$out/furrow_forward.jsonl"
python3 - "$out" > "$out/maml.md" <<'PY'
import glob, json, sys
d = sys.argv[1]
def best(side):
    # Smallest median per meta-gradient order over the rounds (the anchor's lines carry no op).
    rows = {}
    for path in sorted(glob.glob(f"{d}/{side}_maml.r*.jsonl")):
        for line in open(path):
            if line.strip().startswith("{"):
                r = json.loads(line)
                o = r["order"]
                r["rounds"] = rows.get(o, {}).get("rounds", 0) + 1
                if o not in rows or r["median_s"] < rows[o]["median_s"]:
                    rows[o] = r
                else:
                    rows[o]["rounds"] = r["rounds"]
    with open(f"{d}/{side}_maml.jsonl", "w") as f:
        for o in sorted(rows, reverse=True):
            f.write(json.dumps(rows[o], sort_keys=True) + "\n")
    return rows
t, f = best("torch"), best("furrow")
print("| MAML++ iteration | torch median s | furrow median s | furrow/torch | torch peak RSS MiB | furrow peak RSS MiB |")
print("|---|---:|---:|---:|---:|---:|")
for o in sorted(t, reverse=True):
    if o in f:
        a, b = t[o], f[o]
        print(f"| 5x3x{a['h']}x{a['w']}, 3 steps, order {o} | {a['median_s']:.2f} | {b['median_s']:.2f} | {b['median_s']/a['median_s']:.2f} | {a['peak_rss_mib']} | {b['peak_rss_mib']:.0f} |")
PY
ceiling after
python3 scripts/compare.py "$out/torch_kernels.jsonl" "$out/furrow_kernels.jsonl" > "$out/kernels.md"
# The pairs statistic beside it: per row, the ratio within each round and its median.
if [ "${KERNELS:-interleaved}" != suites ]; then
  python3 scripts/round_ratios.py "$out" > "$out/kernel-rounds.md"
fi
python3 - "$out" > "$out/ceiling.md" <<'PY'
import json, sys
d = sys.argv[1]
ceil = [json.loads(l) for l in open(f"{d}/ceiling.jsonl") if l.strip()]
rows = [json.loads(l) for l in open(f"{d}/furrow_kernels.jsonl") if l.strip().startswith("{")]
conv3 = [r for r in rows if r["op"].startswith("conv3x3") and r.get("gflops")]
top = max(c["gflops"] for c in ceil)
target = 0.6 * top
below = [r for r in conv3 if r["gflops"] < target]
print(f"fp32 ceiling (PyTorch sgemm 2048x2048, 2 threads, best round): "
      + ", ".join(f"{c['gflops']} at {c['utc']}" for c in ceil)
      + f"; 60 % of the higher: {target:.1f} GFLOP/s.")
print(f"furrow's 3x3 rows: {len(conv3)}, {min(r['gflops'] for r in conv3):.1f}-{max(r['gflops'] for r in conv3):.1f} GFLOP/s; "
      f"below 60 % of the ceiling: {len(below)}"
      + "".join(f"\n- {r['op']} {r['shape']}: {r['gflops']}" for r in below))
PY
python3 scripts/compare.py "$out/torch_forward.jsonl" "$out/furrow_forward.jsonl" > "$out/forward.md"
cat "$out/machine.txt" "$out/ceiling.md" "$out/kernels.md" "$out/forward.md" "$out/maml.md"
