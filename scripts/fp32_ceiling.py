"""The machine's fp32 ceiling as ../shared/anchors/pytorch/README.md measures it: PyTorch's own
sgemm at 2048x2048 on the given threads. Prints one JSON line: the GFLOP/s of each round (the
median of 10 products) and their best, and the time it was taken.

usage: ~/.cache/furrow-anchor-venv/bin/python scripts/fp32_ceiling.py [--threads 2] [--rounds 5]
"""
import argparse, json, time
import torch

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument('--threads', type=int, default=2)
ap.add_argument('--rounds', type=int, default=5)
ap.add_argument('--n', type=int, default=2048)
a = ap.parse_args()
torch.set_num_threads(a.threads)
torch.manual_seed(0)
x, y = torch.randn(a.n, a.n), torch.randn(a.n, a.n)
for _ in range(3):
    x @ y
flops = 2 * a.n ** 3
rounds = []
for _ in range(a.rounds):
    ts = []
    for _ in range(10):
        t = time.perf_counter()
        x @ y
        ts.append(time.perf_counter() - t)
    ts.sort()
    rounds.append(round(flops / ts[len(ts) // 2] / 1e9, 1))
print(json.dumps(dict(op='sgemm', n=a.n, threads=a.threads, gflops_rounds=rounds, gflops=max(rounds),
                      utc=time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime()), torch=torch.__version__)))
