"""furrow's and PyTorch's kernel rows, measured shape by shape in alternation.

For each round and each distinct kernel shape of the keypoint net, this process times the shape's
ops in PyTorch (the tensors and calls of torch_kernels_bench.py, and its protocol: 3 warm calls,
at least 7 calls and --min-time seconds, rows whose median exceeds 1.5x their fastest call
measured again up to --retries times), and `furrow bench kernels --shape S --filter BASE` times
the same shape in a fresh process under the same protocol. Which side goes first alternates from
shape to shape and from round to round. Both sides of a row are thus measured within seconds of
each other, so a phase of load on a shared host (they last from ~150 ms to minutes on the VM the
README's figures come from) hits both instead of deciding the row; measuring each side's whole
suite in turn put the two sides of a row minutes apart.

Writes OUT/torch_kernels.rR.jsonl and OUT/furrow_kernels.rR.jsonl for each round R (the fields of
the two benches; torch rows also get `busy_before`), which scripts/best_of.py merges and
scripts/compare.py joins, as scripts/bench_side_by_side.sh does.

usage: ~/.cache/furrow-anchor-venv/bin/python scripts/bench_kernels_interleaved.py \\
           --furrow target/release/furrow --out DIR [--rounds 4] [--threads 2] [--batch 5] \\
           [--sizes 128x160,224x320] [--min-time 0.4] [--retries 3] [--quiet-wait 1] [--only S]
"""
import argparse, json, os, subprocess, sys, time
sys.dont_write_bytecode = True  # no __pycache__ in the repository
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from benchutil import timeit, wait_quiet, sig, loadavg1
import torch
from torch_kernels_bench import shape_groups, build

# furrow's op-name prefix for each kind of torch group key (convs use their own base).
FAMILY = dict(maxpool='maxpool3x3_s2', upsample='upsample2x', bn='bn_train')


def torch_rows(g, shape, a):
    """Times one shape's ops in PyTorch; rows as torch_kernels_bench.py prints them."""
    busy = wait_quiet(a.quiet_wait)
    rows = []
    with torch.no_grad():
        for op, fn, flops in build(g['op']):
            best, attempts = None, 0
            for _ in range(1 + a.retries):
                med, fast, reps = timeit(fn, 3, 7, a.min_time)
                attempts += 1
                if best is None or med < best[0]:
                    best = (med, fast, reps)
                if best[0] <= 1.5 * best[1]:
                    break
            med, fast, reps = best
            rows.append(dict(
                op=op, shape=shape, median_s=sig(med),
                gflops=round(flops / med / 1e9, 2) if flops else None, impl='torch', threads=a.threads,
                min_s=sig(fast), uses=len(g['layers']), layers=','.join(g['layers']), reps=reps,
                attempts=attempts, busy_before=busy, loadavg1=loadavg1(), noisy=med > 1.5 * fast))
    return rows


def furrow_rows(base, shape, a):
    """Times one shape's ops in a fresh `furrow bench kernels` process; its JSON rows."""
    wait_quiet(a.quiet_wait)
    cmd = [a.furrow, 'bench', 'kernels', '--batch', str(a.batch), '--sizes', a.sizes,
           '--min-time', str(a.min_time), '--retries', str(a.retries), '--filter', base, '--shape', shape]
    env = dict(os.environ, RAYON_NUM_THREADS=str(a.threads))
    out = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed ({out.returncode}): {out.stderr.strip()}")
    rows = [json.loads(line) for line in out.stdout.splitlines() if line.startswith('{')]
    if not rows:
        sys.exit(f"{' '.join(cmd)} printed no rows")
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--furrow', default='target/release/furrow', help='the furrow binary')
    ap.add_argument('--out', required=True, help='directory for the per-round JSONL files')
    ap.add_argument('--rounds', type=int, default=4)
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--batch', type=int, default=5)
    ap.add_argument('--sizes', default='128x160,224x320')
    ap.add_argument('--min-time', type=float, default=0.4)
    ap.add_argument('--retries', type=int, default=3)
    ap.add_argument('--quiet-wait', type=float, default=1.0,
                    help='before each side of a shape, wait up to this many seconds for the CPUs to be idle')
    ap.add_argument('--only', action='append', default=[],
                    help='only the shapes whose "KIND SHAPE" contains this (repeatable), e.g. "conv3x3_s1 5x384x28x40"')
    a = ap.parse_args()
    if not os.path.exists(a.furrow):
        sys.exit(f'{a.furrow}: no such binary (cargo build --release)')
    os.makedirs(a.out, exist_ok=True)
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    groups = [(key, g) for key, g in shape_groups(a.batch, a.sizes).items()
              if not a.only or any(o in f'{key[0]} {key[1]}' for o in a.only)]
    if not groups:
        sys.exit(f'no shape matches {a.only}')
    t0 = time.perf_counter()
    for rnd in range(1, a.rounds + 1):
        trows, frows = [], []
        for i, ((kind, shape), g) in enumerate(groups):
            base = FAMILY.get(kind, kind)
            sides = [lambda: trows.extend(torch_rows(g, shape, a)),
                     lambda: frows.extend(furrow_rows(base, shape, a))]
            if (i + rnd) % 2:
                sides.reverse()
            for side in sides:
                side()
            print(f'\rround {rnd}/{a.rounds}: {i + 1}/{len(groups)} shapes, {time.perf_counter() - t0:.0f} s',
                  end='', file=sys.stderr, flush=True)
        for name, rows in (('torch', trows), ('furrow', frows)):
            with open(os.path.join(a.out, f'{name}_kernels.r{rnd}.jsonl'), 'w') as f:
                for r in rows:
                    f.write(json.dumps(r) + '\n')
    print(f'\n# torch {torch.__version__}, {a.threads} threads, {len(groups)} shapes x {a.rounds} rounds, '
          f'{time.perf_counter() - t0:.0f} s', file=sys.stderr)


if __name__ == '__main__':
    main()
