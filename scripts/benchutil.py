"""Shared timing helpers for the torch anchor benches (stdlib only)."""
import os, statistics, time


def _cpu_jiffies():
    with open('/proc/stat') as f:
        v = list(map(int, f.readline().split()[1:]))
    idle = v[3] + v[4]  # idle + iowait
    return sum(v[:8]) - idle, sum(v[:8])


def cpu_busy(window=0.25):
    """Fraction of all CPUs busy during `window` seconds while this process sleeps (= other jobs)."""
    b0, t0 = _cpu_jiffies()
    time.sleep(window)
    b1, t1 = _cpu_jiffies()
    return (b1 - b0) / max(1, t1 - t0)


def wait_quiet(max_wait, threshold=0.2):
    """Wait up to max_wait seconds for the machine to be (nearly) idle. Returns the last busy fraction seen."""
    t_end = time.perf_counter() + max_wait
    busy = cpu_busy()
    while busy > threshold and time.perf_counter() < t_end:
        time.sleep(0.25)
        busy = cpu_busy()
    return round(busy, 2)


def timeit(fn, warm, min_reps, min_time, max_reps=200):
    """Warm up, then repeat until at least min_reps runs and min_time seconds. Returns (median, min, reps)."""
    for _ in range(warm):
        fn()
    times = []
    t_start = time.perf_counter()
    while len(times) < min_reps or (time.perf_counter() - t_start < min_time and len(times) < max_reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times), len(times)


def sig(x, digits=6):
    return float(f'{x:.{digits}g}')


def loadavg1():
    return round(os.getloadavg()[0], 2)


def keep_best(rows, prev_path):
    """Merge freshly measured rows with an earlier JSONL file of the same bench: per (op, shape) keep
    the row with the lower median_s, and count in `runs` how many runs have competed for it."""
    import json
    prev = {}
    if prev_path and os.path.exists(prev_path):
        with open(prev_path) as f:
            for line in f:
                line = line.strip()
                if line and not line.startswith('#'):
                    r = json.loads(line)
                    prev[(r['op'], r.get('shape'))] = r
    out = []
    for r in rows:
        p = prev.get((r['op'], r.get('shape')))
        runs = (p.get('runs', 1) if p else 0) + 1
        best = p if p is not None and p['median_s'] < r['median_s'] else r
        out.append(dict(best, runs=runs))
    return out
