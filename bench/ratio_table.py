#!/usr/bin/env python3
"""Prints a ratio table from Google Benchmark JSON whose names are <Kernel>/<case>/<impl>.

For each <Kernel>/<case>, every impl's time per iteration and, as "x pilekit_cpu", how many
times faster pilekit_cpu is than it (> 1: pilekit_cpu is faster). When both report
items_per_second (e.g. targets or configurations per second, for runs over different batch
sizes), the ratio is of those rates, both on wall-clock time: Google Benchmark divides by the
benchmark thread's CPU time unless the run uses real time (a "real_time" name suffix), which
for multi-threaded code (pilekit's oneTBB, LibTorch's OpenMP) is not the elapsed time, so the
rate is recomputed from the items per iteration and the real time. Otherwise the ratio is of
the (real) times. Suffixes Google Benchmark appends
(real_time, iterations:N, ...) are ignored. Uses the median aggregate when the run had
repetitions, else the single run.
"""
import re
import json
import sys
from collections import OrderedDict


SUFFIX = re.compile(r"^(real_time|process_time|manual_time|iterations:\d+|min_time:.*|repeats:\d+|threads:\d+)$")


def load(path):
    with open(path) as f:
        data = json.load(f)
    rows = OrderedDict()
    for b in data["benchmarks"]:
        name = b.get("run_name", b["name"])
        agg = b.get("aggregate_name")
        if agg not in (None, "median"):
            continue
        parts = [p for p in name.split("/") if not SUFFIX.match(p)]
        if len(parts) < 3:
            continue
        key, impl = "/".join(parts[:-1]), parts[-1]
        unit = b.get("time_unit", "ns")
        scale = {"ns": 1e-3, "us": 1.0, "ms": 1e3, "s": 1e6}[unit]
        rate = b.get("items_per_second")
        if rate:  # items per iteration, then per second of real time
            real = "real_time" in name.split("/")
            per_iter = rate * (b["real_time"] if real else b["cpu_time"]) * scale * 1e-6
            rate = per_iter / (b["real_time"] * scale * 1e-6)
        if agg == "median" or impl not in rows.get(key, {}):
            rows.setdefault(key, OrderedDict())[impl] = (b["real_time"] * scale, rate)
    return data.get("context", {}), rows


def main():
    if len(sys.argv) != 2:
        print("usage: ratio_table.py BENCH.json", file=sys.stderr)
        return 2
    ctx, rows = load(sys.argv[1])
    print(f"\nmachine: {ctx.get('num_cpus', '?')} CPUs @ {ctx.get('mhz_per_cpu', '?')} MHz, "
          f"pilekit {ctx.get('pilekit_version', '?')} ({ctx.get('pilekit_build_type', '?')}, "
          f"SIMD {ctx.get('pilekit_cpu_simd', '?')}, {ctx.get('pilekit_cpu_threads', '?')} threads, "
          f"{ctx.get('pilekit_cuda_devices', '0')} CUDA devices), {ctx.get('date', '')}")
    print(f"{'benchmark':52s} {'impl':22s} {'time [us]':>12s} {'x pilekit_cpu':>14s}")
    for key, impls in rows.items():
        base = impls.get("pilekit_cpu")
        for impl, (t, rate) in impls.items():
            ratio = f"{'-':>14s}"
            if base:
                if rate and base[1]:
                    ratio = f"{base[1] / rate:14.2f}"
                else:
                    ratio = f"{t / base[0]:14.2f}"
            print(f"{key:52s} {impl:22s} {t:12.2f} {ratio}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
