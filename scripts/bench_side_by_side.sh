#!/usr/bin/env bash
# furrow against PyTorch on the same machine in one run: kernels and the full forward pass.
# Usage: scripts/bench_side_by_side.sh [OUT_DIR]   (needs the anchor venv, see scripts/README.md)
# Run on a quiet machine: nothing else compiling. Writes the four JSONL files and two tables.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-bench-out}
py=${FURROW_TORCH_PY:-$HOME/.cache/furrow-anchor-venv/bin/python}
mkdir -p "$out"
cargo build --release -q
furrow=target/release/furrow
{ echo "date: $(date -u +%FT%TZ)"; lscpu | grep -E 'Model name|^CPU\(s\)'; "$py" -c 'import torch; print("torch", torch.__version__)'; } > "$out/machine.txt"
"$py" scripts/torch_kernels_bench.py --threads 2 > "$out/torch_kernels.jsonl"
RAYON_NUM_THREADS=2 "$furrow" bench kernels > "$out/furrow_kernels.jsonl"
"$py" scripts/torch_forward_bench.py --threads 2 > "$out/torch_forward.jsonl"
RAYON_NUM_THREADS=2 "$furrow" bench forward > "$out/furrow_forward.jsonl"
python3 scripts/compare.py "$out/torch_kernels.jsonl" "$out/furrow_kernels.jsonl" > "$out/kernels.md"
python3 scripts/compare.py "$out/torch_forward.jsonl" "$out/furrow_forward.jsonl" > "$out/forward.md"
cat "$out/machine.txt" "$out/kernels.md" "$out/forward.md"
