#!/usr/bin/env bash
# One MAML++ meta-iteration, furrow against PyTorch's anchor, in alternating pairs (the host's
# speed drifts 2-3x within a session, so only pairs measured seconds apart are compared).
# Usage: PAIRS=5 H=128 W=160 [ITERS=3] scripts/bench_maml_pairs.sh [OUT_DIR]    (default bench-out/maml-pairs)
# Each pair runs both sides once per order (2, then 1), whichever side went second last time
# going first; every run is a fresh process of ITERS timed iterations after one warm-up (its
# median and peak RSS are kept).
# BUSY=1 keeps one core busy with a spinning process during the runs (a robot running other
# nodes). FURROW_TORCH_PY / FURROW_ANCHORS as in bench_side_by_side.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-bench-out/maml-pairs}
py=${FURROW_TORCH_PY:-$HOME/.cache/furrow-anchor-venv/bin/python}
anchors=${FURROW_ANCHORS:-../shared/anchors/pytorch}
pairs=${PAIRS:-5} h=${H:-128} w=${W:-160} iters=${ITERS:-3}
[ -f "$anchors/maml_step.py" ] || { echo "$anchors/maml_step.py not found: set FURROW_ANCHORS" >&2; exit 1; }
mkdir -p "$out"
cargo build --release -q
furrow=target/release/furrow
spin=
if [ "${BUSY:-0}" = 1 ]; then
  python3 -c 'while True: pass' & spin=$!
  trap 'kill $spin' EXIT
fi
rows="$out/pairs-${h}x${w}${spin:+-busy}.jsonl"
: > "$rows"
torch_run() { "$py" "$anchors/maml_step.py" --h "$h" --w "$w" --k 5 --steps 3 --tasks 1 --order "$1" --threads 2 --iters "$iters" | grep '^{' | tail -1; }
furrow_run() { RAYON_NUM_THREADS=2 "$furrow" bench maml --h "$h" --w "$w" --k 5 --steps 3 --tasks 1 --order "$1" --iters "$iters" | grep '^{' | tail -1; }
for p in $(seq "$pairs"); do
  for order in 2 1; do
    if (( p % 2 )); then t=$(torch_run $order); f=$(furrow_run $order); else f=$(furrow_run $order); t=$(torch_run $order); fi
    printf '{"pair": %d, "order": %d, "torch": %s, "furrow": %s}\n' "$p" "$order" "$t" "$f" >> "$rows"
  done
done
python3 - "$rows" <<'PY'
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
for order in (2, 1):
    rs = [r for r in rows if r["order"] == order]
    ratios = [r["furrow"]["median_s"] / r["torch"]["median_s"] for r in rs]
    t = statistics.median(r["torch"]["median_s"] for r in rs)
    f = statistics.median(r["furrow"]["median_s"] for r in rs)
    tm = statistics.median(r["torch"]["peak_rss_mib"] for r in rs)
    fm = statistics.median(r["furrow"]["peak_rss_mib"] for r in rs)
    print(f"order {order}: {len(rs)} pairs, furrow/torch time median {statistics.median(ratios):.2f} "
          f"(pairs {min(ratios):.2f}-{max(ratios):.2f}); torch {t:.2f} s, furrow {f:.2f} s; "
          f"peak RSS torch {tm:.0f} MiB, furrow {fm:.0f} MiB ({fm / tm:.2f}x)")
PY
