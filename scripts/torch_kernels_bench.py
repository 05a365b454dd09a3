"""PyTorch per-kernel anchor: the keypoint U-Net's real conv / pool / upsample / batch-norm shapes.

Times, in float32 on the CPU, every distinct layer shape of the CropFollow++ keypoint net (ResNet-18
encoder, base width 64) at batch 5 for inputs 3x128x160 and 3x224x320: forward, backward w.r.t. the
input and backward w.r.t. the weight, each on its own. Prints one JSON object per line:

  {"op": "conv3x3_s1_fwd", "shape": "5x64x56x80->64", "median_s": ..., "gflops": ..., "impl": "torch",
   "threads": 2, "uses": 5, "layers": "layer1.0.conv1,..."}

`shape` is NxCinxHxW->Cout of the op's *input* for convs, NxCxHxW of the input for the other ops.
`gflops` = 2*N*Cout*OH*OW*Cin*KH*KW / median_s / 1e9 for convs (the same count for all three
directions), null for the other ops. Extra fields: `min_s` (fastest repeat), `uses` (how many times
the shape occurs in one forward pass), `layers`, `reps`, `busy_before` (fraction of all CPUs that other
jobs used just before this op was timed, after waiting up to --quiet-wait s for it to fall under 0.2)
`loadavg1`, `attempts` and `noisy`. With other jobs on a 2-core machine OpenMP's 2 threads get
descheduled at barriers and medians jump to multiples of the scheduler slice. So a row is *noisy* if
busy_before > 0.2 or its median exceeds 1.5x its min; after the first pass over all shapes, noisy
rows are re-measured (up to --retries more times, none started after --budget seconds), keeping the
attempt with the lowest median. median_s is thus the median of the repeats in the quietest attempt.
Rows still flagged noisy at the end deserve little trust; compare.py marks them with `*`.
`--keep-best PREV.jsonl` merges with an earlier run (per row the lower median wins, `runs` counts the
runs), so quiet moments of several runs on a shared machine add up:
    python scripts/torch_kernels_bench.py --keep-best bench-out/torch_kernels.jsonl > /tmp/k && mv /tmp/k bench-out/torch_kernels.jsonl

Backward is timed through `torch.ops.aten.convolution_backward` with an `output_mask` that asks for
only one gradient. That is the kernel autograd's ConvolutionBackward0 node calls in training (and what
`torch.nn.grad.conv2d_input` / `conv2d_weight` call too); in a real training step autograd asks for
both masks at once ([True, True, bias]), except for the stem, whose input needs no gradient.
Pool / upsample / BN use the aten ops autograd records in training mode:
max_pool2d_with_indices (+ _backward), upsample_bilinear2d (+ _backward, align_corners=True),
native_batch_norm (training=True, momentum 0.1, eps 1e-5) (+ native_batch_norm_backward, all three grads).

usage: ~/.cache/furrow-anchor-venv/bin/python scripts/torch_kernels_bench.py [--threads 2] [--batch 5]
           [--sizes 128x160,224x320] [--min-time 0.4] [--min-reps 7] [--quiet-wait 1]
           [--retries 3] [--budget 150] > bench-out/torch_kernels.jsonl
"""
import argparse, json, os, sys, time
sys.dont_write_bytecode = True  # no __pycache__ in the repository
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from benchutil import timeit, wait_quiet, sig, loadavg1, keep_best
import torch
import torch.nn.functional as F

aten = torch.ops.aten


def net_ops(n, h, w, c=64):
    """Every conv / pool / upsample / bn of the keypoint net's forward, in order, as dicts."""
    ops = []

    def conv(layer, cin, hh, ww, cout, k, s, bias=False):
        ops.append(dict(kind='conv', layer=layer, n=n, cin=cin, h=hh, w=ww, cout=cout, k=k, s=s, p=k // 2, bias=bias))

    h2, w2, h4, w4, h8, w8 = h // 2, w // 2, h // 4, w // 4, h // 8, w // 8
    h16, w16, h32, w32 = h // 16, w // 16, h // 32, w // 32
    conv('conv1', 3, h, w, c, 7, 2)
    ops.append(dict(kind='maxpool', layer='maxpool', shape=(n, c, h2, w2)))
    for b in range(2):
        conv(f'layer1.{b}.conv1', c, h4, w4, c, 3, 1); conv(f'layer1.{b}.conv2', c, h4, w4, c, 3, 1)
    ops.append(dict(kind='bn', layer='layer1.*.bn*', shape=(n, c, h4, w4)))
    for li, (cin, cout, hi, wi, ho, wo) in enumerate([(c, 2 * c, h4, w4, h8, w8), (2 * c, 4 * c, h8, w8, h16, w16),
                                                      (4 * c, 8 * c, h16, w16, h32, w32)], start=2):
        conv(f'layer{li}.0.conv1', cin, hi, wi, cout, 3, 2)
        conv(f'layer{li}.0.conv2', cout, ho, wo, cout, 3, 1)
        conv(f'layer{li}.0.downsample.0', cin, hi, wi, cout, 1, 2)
        conv(f'layer{li}.1.conv1', cout, ho, wo, cout, 3, 1); conv(f'layer{li}.1.conv2', cout, ho, wo, cout, 3, 1)
    for name, (cup, hi, wi, cskip, cout) in [('up1', (8 * c, h32, w32, 4 * c, 4 * c)), ('up2', (4 * c, h16, w16, 2 * c, 2 * c)),
                                             ('up3', (2 * c, h8, w8, c, c))]:
        ops.append(dict(kind='upsample', layer=name, shape=(n, cup, hi, wi)))
        conv(f'{name}.conv.0', cup + cskip, 2 * hi, 2 * wi, cout, 3, 1)
        conv(f'{name}.conv.3', cout, 2 * hi, 2 * wi, cout, 3, 1)
    conv('head', c, h4, w4, 3, 1, 1, bias=True)
    return ops


def build_names(o):
    if o['kind'] == 'conv':
        base = f"conv{o['k']}x{o['k']}_s{o['s']}"
        return [(base + sfx, None, None) for sfx in ('_fwd', '_bwd_input', '_bwd_weight')]
    pre = dict(maxpool='maxpool3x3_s2', upsample='upsample2x', bn='bn_train')[o['kind']]
    return [(pre + '_fwd', None, None), (pre + '_bwd', None, None)]


def conv_key(o):
    return (f"conv{o['k']}x{o['k']}_s{o['s']}", f"{o['n']}x{o['cin']}x{o['h']}x{o['w']}->{o['cout']}")


def shape_groups(batch, sizes):
    """Distinct shapes of the net at batch `batch` for the comma-separated `sizes` (HxW), in the
    net's order: {(base, shape): dict(op=..., layers=[where it occurs])}."""
    groups = {}
    for size in sizes.split(','):
        h, w = map(int, size.split('x'))
        for o in net_ops(batch, h, w):
            if o['kind'] == 'conv':
                base, shape = conv_key(o)
            else:
                base, shape = o['kind'], 'x'.join(map(str, o['shape']))
            g = groups.setdefault((base, shape), dict(op=o, layers=[]))
            g['layers'].append(o['layer'])
    return groups


def build(o):
    """Allocate one shape's tensors; return [(op name, fn, flops)]."""
    if o['kind'] == 'conv':
        n, cin, h, w, cout, k, s, p = (o[x] for x in ('n', 'cin', 'h', 'w', 'cout', 'k', 's', 'p'))
        base = f'conv{k}x{k}_s{s}'
        x = torch.randn(n, cin, h, w)
        wt = torch.randn(cout, cin, k, k) * (2.0 / (cin * k * k)) ** 0.5
        b = torch.randn(cout) if o['bias'] else None
        y = F.conv2d(x, wt, b, s, p)
        gy = torch.randn_like(y)
        flops = 2 * n * cout * y.shape[2] * y.shape[3] * cin * k * k
        bias_sizes = [cout] if o['bias'] else None
        bwd = lambda mask: aten.convolution_backward(gy, x, wt, bias_sizes, [s, s], [p, p], [1, 1],
                                                     False, [0, 0], 1, mask)
        # sanity: the masked kernel returns what autograd returns
        if base == 'conv3x3_s2' and cin == 64:
            with torch.enable_grad():
                xr, wr = x.clone().requires_grad_(), wt.clone().requires_grad_()
                gx_ref, gw_ref = torch.autograd.grad(F.conv2d(xr, wr, None, s, p), [xr, wr], gy)
            gx, _, _ = bwd([True, False, False]); _, gw, _ = bwd([False, True, False])
            assert torch.allclose(gx, gx_ref, rtol=1e-4, atol=1e-4) and torch.allclose(gw, gw_ref, rtol=1e-3, atol=1e-2)
        return [(base + '_fwd', lambda: F.conv2d(x, wt, b, s, p), flops),
                (base + '_bwd_input', lambda: bwd([True, False, False]), flops),
                (base + '_bwd_weight', lambda: bwd([False, True, False]), flops)]
    n, c, h, w = o['shape']
    x = torch.randn(n, c, h, w)
    if o['kind'] == 'maxpool':
        y, idx = aten.max_pool2d_with_indices(x, [3, 3], [2, 2], [1, 1])
        gy = torch.randn_like(y)
        return [('maxpool3x3_s2_fwd', lambda: aten.max_pool2d_with_indices(x, [3, 3], [2, 2], [1, 1]), None),
                ('maxpool3x3_s2_bwd', lambda: aten.max_pool2d_with_indices_backward(
                    gy, x, [3, 3], [2, 2], [1, 1], [1, 1], False, idx), None)]
    if o['kind'] == 'upsample':
        gy = torch.randn(n, c, 2 * h, 2 * w)
        return [('upsample2x_fwd', lambda: F.interpolate(x, scale_factor=2, mode='bilinear', align_corners=True), None),
                ('upsample2x_bwd', lambda: aten.upsample_bilinear2d_backward(
                    gy, [2 * h, 2 * w], [n, c, h, w], True, None, None), None)]
    assert o['kind'] == 'bn'
    wt, b = torch.rand(c) + 0.5, torch.randn(c)
    rm, rv = torch.zeros(c), torch.ones(c)
    y, sm, si = aten.native_batch_norm(x, wt, b, rm, rv, True, 0.1, 1e-5)
    gy = torch.randn_like(y)
    return [('bn_train_fwd', lambda: aten.native_batch_norm(x, wt, b, rm, rv, True, 0.1, 1e-5), None),
            ('bn_train_bwd', lambda: aten.native_batch_norm_backward(
                gy, x, wt, rm, rv, sm, si, True, 1e-5, [True, True, True]), None)]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--batch', type=int, default=5)
    ap.add_argument('--sizes', default='128x160,224x320')
    ap.add_argument('--warm', type=int, default=3)
    ap.add_argument('--min-reps', type=int, default=7)
    ap.add_argument('--min-time', type=float, default=0.4, help='keep repeating until this many seconds per op')
    ap.add_argument('--retries', type=int, default=3, help='re-measure noisy rows up to this many more times')
    ap.add_argument('--budget', type=float, default=150.0,
                    help='seconds: no quiet waits after half of it, no retried shape starts after it')
    ap.add_argument('--keep-best', metavar='PREV.jsonl',
                    help='merge with an earlier output: per row keep whichever run has the lower median_s')
    ap.add_argument('--quiet-wait', type=float, default=1.0,
                    help='before each timing, wait up to this many seconds for other jobs to leave the CPUs idle (0: just sample)')
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    t_all = time.perf_counter()

    groups = shape_groups(a.batch, a.sizes)

    def measure(fn):
        # the quiet wait is skipped once half the budget is gone, so a busy machine cannot stretch the run
        quiet = a.quiet_wait if time.perf_counter() - t_all < a.budget / 2 else 0.0
        busy = wait_quiet(quiet)
        med, best, reps = timeit(fn, a.warm, a.min_reps, a.min_time)
        return dict(median=med, best=best, reps=reps, busy=busy, load=loadavg1())

    def noisy(r):
        return (r['busy'] is not None and r['busy'] > 0.2) or r['median'] > 1.5 * r['best']

    results, order = {}, []  # (op, shape) -> dict(best attempt..., attempts, flops, g)
    with torch.no_grad():
        for rnd in range(1 + a.retries):
            todo = [(key, g) for key, g in groups.items()
                    if rnd == 0 or any(noisy(results[(op, key[1])]) for op, _, _ in build_names(g['op']))]
            for key, g in todo:
                if rnd > 0 and time.perf_counter() - t_all > a.budget:
                    break
                for op, fn, flops in build(g['op']):
                    k2 = (op, key[1])
                    r = measure(fn)
                    old = results.get(k2)
                    if old is None:
                        order.append(k2)
                        results[k2] = dict(r, attempts=1, flops=flops, g=g)
                    elif noisy(old):
                        keep = r if r['median'] < old['median'] else {x: old[x] for x in r}
                        results[k2] = dict(keep, attempts=old['attempts'] + 1, flops=flops, g=g)
    rows = []
    for op, shape in order:
        r = results[(op, shape)]; g = r['g']; flops = r['flops']
        rows.append(dict(
            op=op, shape=shape, median_s=sig(r['median']),
            gflops=round(flops / r['median'] / 1e9, 2) if flops else None, impl='torch', threads=a.threads,
            min_s=sig(r['best']), uses=len(g['layers']), layers=','.join(g['layers']), reps=r['reps'],
            attempts=r['attempts'], busy_before=r['busy'], loadavg1=r['load'], noisy=noisy(r)))
    if a.keep_best:
        rows = keep_best(rows, a.keep_best)
    for r in rows:
        print(json.dumps(r))
    n_noisy = sum(bool(r['noisy']) for r in rows)
    print(f'# torch {torch.__version__}, {a.threads} threads, {len(order)} rows, {n_noisy} still noisy, '
          f'total {time.perf_counter() - t_all:.1f} s', file=sys.stderr)


if __name__ == '__main__':
    main()
