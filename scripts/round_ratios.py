"""Per kernel row, the furrow/torch time ratio within each round of an interleaved run, and its
median over the rounds: the pairs statistic (each round's two sides ran seconds apart), where
best_of.py + compare.py take each side's fastest round on its own.

usage: python3 scripts/round_ratios.py DIR [--over 1.0]
   DIR holds torch_kernels.rR.jsonl and furrow_kernels.rR.jsonl (bench_kernels_interleaved.py).
Prints a markdown table sorted by the median ratio (highest first; --over: only rows above it),
then the count of rows whose median is above 1 and the geometric mean of the medians.
Standard library only.
"""
import argparse, glob, math, os, re, statistics, sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from compare import load  # noqa: E402  (the same JSONL reader as compare.py)


def rounds(d, side):
    """{round: rows} of one side's per-round files in d."""
    out = {}
    for path in glob.glob(os.path.join(d, f'{side}_kernels.r*.jsonl')):
        m = re.search(r'\.r(\d+)\.jsonl$', path)
        if m:
            out[int(m.group(1))] = load(path)[0]
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('dir')
    ap.add_argument('--over', type=float, default=None)
    a = ap.parse_args()
    torch, furrow = rounds(a.dir, 'torch'), rounds(a.dir, 'furrow')
    common = sorted(set(torch) & set(furrow))
    if not common:
        sys.exit(f'{a.dir}: no round with both torch_kernels.rR.jsonl and furrow_kernels.rR.jsonl')
    rows = []
    for key in furrow[common[0]]:
        ratios = [furrow[r][key]['median_s'] / torch[r][key]['median_s']
                  for r in common if key in furrow[r] and key in torch[r]]
        if ratios:
            plan = furrow[common[0]][key].get('plan') or ''
            rows.append((statistics.median(ratios), key, ratios, plan))
    rows.sort(key=lambda r: -r[0])
    print(f'| op | shape | plan | furrow/torch median over {len(common)} rounds | per round |')
    print('|---|---|---|---:|---|')
    for med, (op, shape), ratios, plan in rows:
        if a.over is None or med > a.over:
            per = ' '.join(f'{x:.2f}' for x in ratios)
            print(f'| {op} | {shape} | {plan} | {med:.2f} | {per} |')
    slower = sum(1 for r in rows if r[0] > 1)
    geo = math.exp(sum(math.log(r[0]) for r in rows) / len(rows))
    print(f'\n{len(rows)} rows, {slower} with a median ratio over 1; geometric mean of the '
          f'medians {geo:.2f}.')


if __name__ == '__main__':
    main()
