"""Merge several bench JSONL runs of one implementation: per (op, shape), keep the run with the
smallest median_s, and record how many runs it was chosen from ("rounds").

usage: python3 scripts/best_of.py RUN1.jsonl RUN2.jsonl ... > BEST.jsonl

scripts/bench_side_by_side.sh runs torch and furrow alternately, several rounds, and merges each
side with this, so that a burst of load from other jobs on a shared machine (whichever side it
hits) does not decide a row. Both sides get the same treatment. Standard library only.
"""
import json, sys


def main(paths):
    best, order, seen = {}, [], {}
    for path in paths:
        with open(path) as f:
            for line in f:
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
                seen[key] = seen.get(key, 0) + 1
                if key not in best:
                    order.append(key)
                    best[key] = r
                elif r['median_s'] < best[key]['median_s']:
                    best[key] = r
    for key in order:
        r = dict(best[key])
        r['rounds'] = seen[key]
        print(json.dumps(r, sort_keys=True))


if __name__ == '__main__':
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
