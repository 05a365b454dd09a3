"""PyTorch anchor: eval-mode forward (torch.no_grad) of the full-width (64) keypoint U-Net.

One JSON line per config (inputs 128x160 and 224x320, batch 1 and 5):

  {"op": "forward_eval", "shape": "5x3x224x320", "batch": 5, "median_s": ..., "peak_rss_mib": ...,
   "impl": "torch", "threads": 2, "min_s": ..., "gflop": ..., "gflops": ..., "init_rss_mib": ...,
   "reps": ..., "attempts": ..., "busy_before": ..., "loadavg1": ..., "noisy": ...}
(min_s, attempts, busy_before, loadavg1, noisy: see torch_kernels_bench.py; up to --attempts timing
windows are taken while they come out noisy (none started after --config-budget s), and the one
with the lowest median is kept. --keep-best PREV.jsonl merges with an earlier run the same way
as torch_kernels_bench.py does.)

Each config runs in a fresh subprocess so `peak_rss_mib` (getrusage ru_maxrss) is that config's own
peak. It includes the Python interpreter and the torch import: `init_rss_mib` is the peak reached
after import + model construction + input allocation, before the first forward, so
peak_rss_mib - init_rss_mib is roughly what the forward itself adds.
`gflop` counts conv FLOPs (2*N*Cout*OH*OW*Cin*KH*KW summed over all 21 convs).
Weights are random (seed 0), float32, NCHW contiguous; BN uses its running statistics (eval mode).

usage: ~/.cache/furrow-anchor-venv/bin/python scripts/torch_forward_bench.py [--threads 2]
           [--configs 128x160:1,128x160:5,224x320:1,224x320:5] > bench-out/torch_forward.jsonl
"""
import argparse, json, os, resource, subprocess, sys, time
sys.dont_write_bytecode = True  # no __pycache__ in the repository
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from benchutil import timeit, wait_quiet, sig, loadavg1, keep_best
import torch, torch.nn as nn, torch.nn.functional as F


# ---- copied verbatim from ../shared/anchors/pytorch/oracle.py (parameter names = torchvision's) ----
class BasicBlock(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False); self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False); self.bn2 = nn.BatchNorm2d(cout)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x):
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)))


class Up(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(),
            nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU())

    def forward(self, x1, x2):
        x1 = F.interpolate(x1, scale_factor=2, mode='bilinear', align_corners=True)
        return self.conv(torch.cat([x2, x1], dim=1))


class KeypointNet(nn.Module):
    """CropFollow++ keypoint U-Net: ResNet-18 encoder of base width c (64 = torchvision)."""
    def __init__(self, c=64):
        super().__init__()
        self.conv1 = nn.Conv2d(3, c, 7, 2, 3, bias=False); self.bn1 = nn.BatchNorm2d(c)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(c, c, 1), BasicBlock(c, c, 1))
        self.layer2 = nn.Sequential(BasicBlock(c, 2 * c, 2), BasicBlock(2 * c, 2 * c, 1))
        self.layer3 = nn.Sequential(BasicBlock(2 * c, 4 * c, 2), BasicBlock(4 * c, 4 * c, 1))
        self.layer4 = nn.Sequential(BasicBlock(4 * c, 8 * c, 2), BasicBlock(8 * c, 8 * c, 1))
        self.up1 = Up(8 * c + 4 * c, 4 * c); self.up2 = Up(4 * c + 2 * c, 2 * c); self.up3 = Up(2 * c + c, c)
        self.head = nn.Conv2d(c, 3, 1)

    def forward(self, x):
        x1 = self.maxpool(F.relu(self.bn1(self.conv1(x))))
        x2 = self.layer1(x1); x3 = self.layer2(x2); x4 = self.layer3(x3); x5 = self.layer4(x4)
        return self.head(self.up3(self.up2(self.up1(x5, x4), x3), x2))
# ---- end of copy ----


def rss_mib():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def child(a):
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    h, w = map(int, a.size.split('x'))
    model = KeypointNet(64).eval()
    x = torch.randn(a.batch, 3, h, w)
    flop = [0]

    def hook(m, inp, out):
        flop[0] += 2 * out.numel() * m.in_channels * m.kernel_size[0] * m.kernel_size[1] // m.groups
    init_rss = rss_mib()
    with torch.no_grad():
        hs = [m.register_forward_hook(hook) for m in model.modules() if isinstance(m, nn.Conv2d)]
        y = model(x)  # first (warm-up) call also counts FLOPs
        for hd in hs:
            hd.remove()
        assert y.shape == (a.batch, 3, h // 4, w // 4)
        # up to --attempts timing windows; a window is noisy if other jobs were busy just before it or
        # its median is 1.5x its fastest repeat; keep the window with the lowest median
        chosen, attempts, t0 = None, 0, time.perf_counter()
        while attempts < a.attempts and (chosen is None or chosen['noisy']) and \
                (chosen is None or time.perf_counter() - t0 < a.config_budget):
            busy = wait_quiet(a.quiet_wait) if a.quiet_wait > 0 else None
            med, best, reps = timeit(lambda: model(x), a.warm - 1 if attempts == 0 else 0, a.min_reps, a.min_time)
            attempts += 1
            r = dict(med=med, best=best, reps=reps, busy=busy, load=loadavg1(),
                     noisy=(busy is not None and busy > 0.2) or med > 1.5 * best)
            if chosen is None or r['med'] < chosen['med']:
                chosen = r
        med, best, reps, busy, load, noisy = (chosen[k] for k in ('med', 'best', 'reps', 'busy', 'load', 'noisy'))
    print(json.dumps(dict(op='forward_eval', shape=f'{a.batch}x3x{h}x{w}', batch=a.batch,
                          median_s=sig(med), peak_rss_mib=round(rss_mib()), impl='torch', threads=a.threads,
                          min_s=sig(best), gflop=round(flop[0] / 1e9, 3), gflops=round(flop[0] / med / 1e9, 2),
                          init_rss_mib=round(init_rss), reps=reps, attempts=attempts, busy_before=busy, loadavg1=load,
                          noisy=noisy)), flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument('--threads', type=int, default=2)
    ap.add_argument('--configs', default='128x160:1,128x160:5,224x320:1,224x320:5')
    ap.add_argument('--warm', type=int, default=2)
    ap.add_argument('--min-reps', type=int, default=7)
    ap.add_argument('--min-time', type=float, default=2.0)
    ap.add_argument('--attempts', type=int, default=3, help='timing windows per config while they come out noisy')
    ap.add_argument('--config-budget', type=float, default=20.0, help='no new timing window after this many s per config')
    ap.add_argument('--quiet-wait', type=float, default=3.0,
                    help='before timing, wait up to this many seconds for other jobs to leave the CPUs idle (0: off)')
    ap.add_argument('--keep-best', metavar='PREV.jsonl',
                    help='merge with an earlier output: per config keep whichever run has the lower median_s')
    ap.add_argument('--child', action='store_true', help=argparse.SUPPRESS)
    ap.add_argument('--size', help=argparse.SUPPRESS)
    ap.add_argument('--batch', type=int, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        return child(a)
    for cfg in a.configs.split(','):
        size, batch = cfg.split(':')
        cmd = [sys.executable, __file__, '--child', '--size', size, '--batch', batch, '--threads', str(a.threads),
               '--warm', str(a.warm), '--min-reps', str(a.min_reps), '--min-time', str(a.min_time),
               '--quiet-wait', str(a.quiet_wait), '--attempts', str(a.attempts),
               '--config-budget', str(a.config_budget)]
        r = subprocess.run(cmd, stdout=subprocess.PIPE, check=True, text=True)
        rows = [json.loads(l) for l in r.stdout.splitlines() if l.strip()]
        if a.keep_best:
            rows = keep_best(rows, a.keep_best)
        for row in rows:
            print(json.dumps(row), flush=True)


if __name__ == '__main__':
    main()
