#!/usr/bin/env python3
"""Compares a benchmark JSON against a saved baseline JSON.

Prints each benchmark's change in time (median aggregate when present) and exits 1 when any
benchmark present in both got slower by more than --threshold percent, 0 otherwise.
"""
import argparse
import json
import sys


def times(path):
    with open(path) as f:
        data = json.load(f)
    out = {}
    for b in data["benchmarks"]:
        agg = b.get("aggregate_name")
        if agg not in (None, "median"):
            continue
        name = b.get("run_name", b["name"])
        scale = {"ns": 1e-3, "us": 1.0, "ms": 1e3, "s": 1e6}[b.get("time_unit", "ns")]
        if agg == "median" or name not in out:
            out[name] = b["real_time"] * scale
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("baseline")
    ap.add_argument("current")
    ap.add_argument("--threshold", type=float, default=25.0, help="allowed slowdown in percent")
    a = ap.parse_args()
    base, cur = times(a.baseline), times(a.current)
    regressions = 0
    print(f"{'benchmark':70s} {'baseline us':>12s} {'current us':>12s} {'change':>8s}")
    for name in sorted(set(base) | set(cur)):
        if name not in base or name not in cur:
            print(f"{name:70s} {'only in ' + ('current' if name in cur else 'baseline'):>34s}")
            continue
        change = 100.0 * (cur[name] - base[name]) / base[name]
        flag = ""
        if change > a.threshold:
            flag = "  REGRESSION"
            regressions += 1
        print(f"{name:70s} {base[name]:12.2f} {cur[name]:12.2f} {change:+7.1f}%{flag}")
    print(f"\n{regressions} regression(s) beyond {a.threshold:.0f}%")
    return 1 if regressions else 0


if __name__ == "__main__":
    sys.exit(main())
