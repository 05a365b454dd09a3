"""Join two bench JSONL files on (op, shape) and print a markdown comparison table.

usage: python3 scripts/compare.py BASE.jsonl OTHER.jsonl [--sort order|ratio|op] [--all]
   e.g. python3 scripts/compare.py bench-out/torch_kernels.jsonl bench-out/furrow_kernels.jsonl

BASE is normally the torch anchor and OTHER furrow (`furrow bench kernels` prints the same fields
with "impl": "furrow"). The ratio column is OTHER median_s / BASE median_s: above 1 means OTHER is
slower. Rows flagged noisy (field `noisy`, or busy_before > 0.2) in either file get a `*`.
Lines that are blank, start with '#', or are not JSON objects are skipped. Standard library only,
so any python3 runs it (no venv needed).
"""
import argparse, json, math, sys


def load(path):
    rows, order = {}, []
    with open(path) as f:
        for ln, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith('#'):
                continue
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue
            if not isinstance(r, dict) or 'op' not in r or 'median_s' not in r:
                continue
            key = (r['op'], str(r.get('shape', '')))
            if key in rows:
                print(f'warning: {path}:{ln}: duplicate {key}, keeping the last', file=sys.stderr)
            else:
                order.append(key)
            rows[key] = r
    return rows, order


def label(rows, path):
    impls = {r.get('impl') for r in rows.values() if r.get('impl')}
    return impls.pop() if len(impls) == 1 else path


def fmt_s(x):
    if x is None:
        return '-'
    return f'{x * 1e3:.3f} ms' if x < 1 else f'{x:.3f} s'


def fmt_g(x):
    return '-' if x is None else f'{x:.1f}'


def is_noisy(r):
    return bool(r.get('noisy')) or (r.get('busy_before') is not None and r['busy_before'] > 0.2)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('base'); ap.add_argument('other')
    ap.add_argument('--sort', choices=['order', 'ratio', 'op'], default='order')
    ap.add_argument('--all', action='store_true', help='also list rows found in only one file')
    a = ap.parse_args()
    A, a_order = load(a.base)
    B, b_order = load(a.other)
    la, lb = label(A, a.base), label(B, a.other)
    if la == lb:
        la, lb = a.base, a.other
    ta = {r.get('threads') for r in A.values()}; tb = {r.get('threads') for r in B.values()}
    if ta != tb:
        print(f'warning: thread counts differ: {la} {sorted(map(str, ta))} vs {lb} {sorted(map(str, tb))}', file=sys.stderr)

    keys = [k for k in a_order if k in B]
    if a.sort == 'ratio':
        keys.sort(key=lambda k: -B[k]['median_s'] / A[k]['median_s'])
    elif a.sort == 'op':
        keys.sort()
    print(f'| op | shape | {la} median | {lb} median | {la} GFLOP/s | {lb} GFLOP/s | {lb}/{la} time |')
    print('|---|---|---:|---:|---:|---:|---:|')
    logs, wa, wb = [], 0.0, 0.0
    for k in keys:
        ra, rb = A[k], B[k]
        ratio = rb['median_s'] / ra['median_s'] if ra['median_s'] > 0 else float('nan')
        if ratio > 0 and math.isfinite(ratio):
            logs.append(math.log(ratio))
        uses = ra.get('uses', rb.get('uses', 1)) or 1
        wa += uses * ra['median_s']; wb += uses * rb['median_s']
        mark = ' *' if is_noisy(ra) or is_noisy(rb) else ''
        print(f"| {k[0]} | {k[1]} | {fmt_s(ra['median_s'])} | {fmt_s(rb['median_s'])} | "
              f"{fmt_g(ra.get('gflops'))} | {fmt_g(rb.get('gflops'))} | {ratio:.2f}{mark} |")
    print()
    if keys:
        gm = math.exp(sum(logs) / len(logs)) if logs else float('nan')
        print(f'{len(keys)} rows matched. Geometric mean of {lb}/{la} time: {gm:.2f}. '
              f'Sum of median_s weighted by `uses`: {la} {fmt_s(wa)}, {lb} {fmt_s(wb)} (ratio {wb / wa:.2f}).')
    only_a = [k for k in a_order if k not in B]
    only_b = [k for k in b_order if k not in A]
    if only_a or only_b:
        print(f'\nOnly in {la}: {len(only_a)} rows; only in {lb}: {len(only_b)} rows.')
        if a.all:
            for name, ks in ((la, only_a), (lb, only_b)):
                for k in ks:
                    print(f'- only in {name}: `{k[0]}` `{k[1]}`')


if __name__ == '__main__':
    main()
