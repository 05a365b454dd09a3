"""Merge several bench JSONL runs of one implementation: per (op, shape), keep the run with the
smallest median_s, and record how many runs it was chosen from ("rounds").

usage: python3 scripts/best_of.py RUN1.jsonl RUN2.jsonl ... > BEST.jsonl

scripts/bench_side_by_side.sh runs torch and furrow alternately, several rounds, and merges each
side with this, so that a burst of load from other jobs on a shared machine (whichever side it
hits) does not decide a row. Both sides get the same treatment. Standard library only.
"""
import json, os, sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from compare import load  # noqa: E402  (the same JSONL reader as compare.py)


def main(paths):
    best, order, seen = {}, [], {}
    for path in paths:
        rows, keys = load(path)
        for key in keys:
            r = rows[key]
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
