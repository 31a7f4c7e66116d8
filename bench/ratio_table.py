#!/usr/bin/env python3
"""Prints a ratio table from Google Benchmark JSON whose names are <Kernel>/<case>/<impl>.

For each <Kernel>/<case>, every impl's time and its ratio to pilekit_cpu (how many times slower
the other implementation is; > 1 means pilekit_cpu is faster). Uses the median aggregate when the
run had repetitions, else the single run.
"""
import json
import sys
from collections import OrderedDict


def load(path):
    with open(path) as f:
        data = json.load(f)
    rows = OrderedDict()
    for b in data["benchmarks"]:
        name = b.get("run_name", b["name"])
        agg = b.get("aggregate_name")
        if agg not in (None, "median"):
            continue
        parts = name.split("/")
        if len(parts) < 3:
            continue
        key, impl = "/".join(parts[:-1]), parts[-1]
        t = b["real_time"] if b.get("time_unit") else b["real_time"]
        unit = b.get("time_unit", "ns")
        scale = {"ns": 1e-3, "us": 1.0, "ms": 1e3, "s": 1e6}[unit]
        if agg == "median" or impl not in rows.get(key, {}):
            rows.setdefault(key, OrderedDict())[impl] = t * scale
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
        for impl, t in impls.items():
            ratio = f"{t / base:14.2f}" if base else f"{'-':>14s}"
            print(f"{key:52s} {impl:22s} {t:12.2f} {ratio}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
