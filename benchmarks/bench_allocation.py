"""Cost of thruster allocation and pulse modulation per call, against plain HiGHS.

    .venv/bin/python benchmarks/bench_allocation.py [--n 3000]

Prints µs per `ThrusterAllocator.allocate` (feasible and saturated requests),
µs per plain `scipy.optimize.linprog` (HiGHS) min-gas solve on the same
feasible wrenches (the baseline, measured in this run), their ratio, the gas
agreement, and µs per `SigmaDeltaModulator.update`. Budget: the base loop runs
at 50 Hz (20 ms), the valves at 10 Hz.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from testbed.config import default_config
from testbed.control.allocation import ThrusterAllocator, min_gas_lp
from testbed.control.modulation import SigmaDeltaModulator


def per_call_us(fn, items) -> float:
    t0 = time.perf_counter()
    for it in items:
        fn(it)
    return (time.perf_counter() - t0) / len(items) * 1e6


def measure(n: int = 3000) -> dict:
    """µs per call of allocate (feasible, saturated), of linprog and of the modulator; gas agreement."""
    cfg = default_config()
    alloc = ThrusterAllocator(cfg)
    B, F = alloc.effectiveness, alloc.force_limits
    rng = np.random.default_rng(0)
    feasible = [B @ (rng.uniform(0, 1, len(F)) * F) for _ in range(n)]
    saturated = [np.array([*rng.uniform(-2, 2, 2), rng.uniform(-0.5, 0.5)]) for _ in range(n)]
    n_lp = max(200, n // 10)  # HiGHS is slow; fewer calls give the same mean

    for w in feasible[:50]:  # warm-up (imports, caches)
        alloc.allocate(w[:2], w[2])
        min_gas_lp(B, F, w)

    us_feas = per_call_us(lambda w: alloc.allocate(w[:2], w[2]), feasible)
    us_sat = per_call_us(lambda w: alloc.allocate(w[:2], w[2]), saturated)
    us_lp = per_call_us(lambda w: min_gas_lp(B, F, w), feasible[:n_lp])
    gas_err = max(abs(alloc.allocate(w[:2], w[2]).total_thrust - min_gas_lp(B, F, w).sum())
                  for w in feasible[:n_lp])
    n_sat = sum(alloc.allocate(w[:2], w[2]).saturated for w in saturated)

    mod = SigmaDeltaModulator(cfg)
    thrusts = [alloc.allocate(w[:2], w[2]).thrusts for w in feasible]
    k = iter(range(10**9))
    us_mod = per_call_us(lambda th: mod.update(next(k) * mod.period, th), thrusts)
    return {"n": n, "n_lp": n_lp, "n_sat": n_sat, "valves": len(F), "candidates": alloc.n_candidates,
            "us_feas": us_feas, "us_sat": us_sat, "us_lp": us_lp, "gas_err": gas_err, "us_mod": us_mod}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=3000, help="calls per measurement")
    args = ap.parse_args()
    m = measure(args.n)
    us_feas, us_sat, us_lp, n_lp = m["us_feas"], m["us_sat"], m["us_lp"], m["n_lp"]

    print(f"valves: {m['valves']}, optimal-basis candidates: {m['candidates']}")
    print(f"allocate, feasible wrench:   {us_feas:8.1f} µs/call  ({args.n} calls)")
    print(f"allocate, saturated request: {us_sat:8.1f} µs/call  ({m['n_sat']} of {args.n} saturated)")
    print(f"linprog HiGHS baseline:      {us_lp:8.1f} µs/call  ({n_lp} calls)")
    print(f"speed-up vs linprog:         {us_lp / us_feas:8.1f} x (feasible), "
          f"{us_lp / us_sat:.1f} x (saturated)")
    print(f"max |gas - LP gas|:          {m['gas_err']:8.2e} N")
    print(f"modulator update:            {m['us_mod']:8.1f} µs/call")
    print(f"share of the 20 ms base period (allocate, saturated): {us_sat / 200:.2f} %")


if __name__ == "__main__":
    main()
