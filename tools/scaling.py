"""Cost per particle-step against the number of balls, the sizes timed in turn in one process.

This VM's speed drifts by 20-40 % from one minute to the next, so timing one
bed size after another (``tools/bench.py --n``) measures the drift as much as
the code. Here every bed (tdem.apparatus.bed: radii 0.9-1.6 mm, Table 1
ball-ball law, six walls) is built first, in one process; then timed chunks
of equal work (about --work particle-steps each, so a small bed takes more
steps a chunk) go round the sizes, --rounds times, so that every size sees
the same minutes of the machine. Each size's figure is the median of its
chunks (neighbour rebuilds fall inside chunks, as in a run). The spread is
the largest median cost per particle-step over the smallest; the
target is at most 1.25 from 2,000 to 200,000 balls, with at most 2 GB of
solver arrays per million balls. How often the list is rebuilt depends on
how much a bed still moves (the larger beds, settled for the same number
of steps, move more), so the step with the rebuilds' time left out and one
rebuild are also given apart (each bed's rebuilds are timed as they happen). The last line: ``spread: <x> ...``.

    python tools/scaling.py [--sizes 2000,14000,50000,200000] [--rounds 10] [--work 4e6] [--settle 1500]
                            [--precision f64]
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import time

import numpy as np

from tdem.apparatus.bed import build_bed
from tdem.config import ARCHES, PRECISIONS, WAIT_POLICIES, SimulationConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="2000,14000,50000,200000", help="comma-separated ball counts")
    parser.add_argument("--rounds", type=int, default=10, help="timed chunks per size, taken in turn")
    parser.add_argument("--work", type=float, default=4e6, help="particle-steps per chunk (steps = work / balls)")
    parser.add_argument("--settle", type=int, default=1500, help="settling steps of each bed before timing")
    parser.add_argument("--arch", default="cpu", choices=ARCHES)
    parser.add_argument("--precision", default=SimulationConfig().precision, choices=PRECISIONS,
                        help="the solver's real type (simulation.precision)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--threads", type=int, default=None, help="CPU threads (default: all cores)")
    parser.add_argument("--wait-policy", default=SimulationConfig().wait_policy, choices=WAIT_POLICIES,
                        help="how the workers wait for each other (simulation.wait_policy)")
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
    if not sizes or min(sizes) < 1 or args.rounds < 1 or args.work < 1:
        parser.error("--sizes needs positive ball counts, --rounds and --work positive values")

    from tdem.solver import awake, runtime

    arch = runtime.init(args.arch, precision=args.precision, threads=args.threads)
    with awake.kept_awake(args.wait_policy, arch, args.threads):
        timed_run(args, sizes)


def timed_run(args, sizes: list[int]) -> None:
    import taichi as ti

    beds = {}
    for n in sizes:
        sim, box, compile_s, prep_s = build_bed(n, args.seed, args.settle, wait_policy=args.wait_policy)
        beds[n] = sim
        print(f"built {n} balls (box {box * 1e3:.1f} mm) in {prep_s:.1f} s", flush=True)

    steps = {n: max(1, round(args.work / n)) for n in sizes}
    rebuild_s = {n: time_rebuilds(beds[n]) for n in sizes}
    chunk_s: dict[int, list[float]] = {n: [] for n in sizes}
    chunk_rebuild_s: dict[int, list[float]] = {n: [] for n in sizes}
    rebuilds = {n: 0 for n in sizes}
    for _ in range(args.rounds):
        for n in sizes:
            sim = beds[n]
            before, spent = sim.search.rebuild_count, sum(rebuild_s[n])
            ti.sync()
            t0 = time.perf_counter()
            sim.step(steps[n])
            ti.sync()
            chunk_s[n].append(time.perf_counter() - t0)
            chunk_rebuild_s[n].append(sum(rebuild_s[n]) - spent)
            rebuilds[n] += sim.search.rebuild_count - before

    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, arch={args.arch}, "
          f"precision {args.precision}, "
          f"wait policy {args.wait_policy}; "
          f"{args.rounds} rounds of chunks of about {args.work:.2g} particle-steps, sizes in turn")
    print("| balls | steps a chunk | per step, median (best) | particle-steps/s, median | ns per particle-step "
          "| rebuilds per 1,000 steps | ns per particle-step, rebuilds left out | one rebuild, ns per ball (median) "
          "| solver arrays |")
    print("|---|---|---|---|---|---|---|---|---|")
    cost, step_cost, rebuild_cost = {}, {}, {}
    for n in sizes:
        per_step = np.array(chunk_s[n]) / steps[n]
        median, best = float(np.median(per_step)), float(per_step.min())
        cost[n] = median / n
        step_cost[n] = float(np.median((np.array(chunk_s[n]) - np.array(chunk_rebuild_s[n])) / steps[n])) / n
        rebuild_cost[n] = float(np.median(rebuild_s[n])) / n if rebuild_s[n] else float("nan")
        mb = beds[n].device_bytes() / 2**20
        print(f"| {n:,} | {steps[n]} | {median * 1e3:.3f} ms ({best * 1e3:.3f}) | {n / median / 1e6:.2f} M "
              f"| {cost[n] * 1e9:.0f} | {1000 * rebuilds[n] / (steps[n] * args.rounds):.1f} "
              f"| {step_cost[n] * 1e9:.0f} | {rebuild_cost[n] * 1e9:.0f} "
              f"| {mb:.1f} MB ({mb / n * 1e6 / 1024:.2f} GB per million) |")
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"peak resident memory of the process, all beds together: {peak_mb:.0f} MB")
    print(f"spread of the step alone (rebuild time left out): {spread(step_cost)}")
    print(f"spread of one rebuild: {spread(rebuild_cost)}")
    print(f"spread: {spread(cost)} (all chunks, rebuilds included: the larger beds, less settled, rebuild more "
          f"often; target <= 1.25)")


def time_rebuilds(sim) -> list[float]:
    """Wrap ``sim.rebuild`` so that every rebuild's wall time is appended to the returned list (the
    CPU backend runs kernels synchronously; sync anyway, for other arches)."""
    import taichi as ti

    spent: list[float] = []
    rebuild = sim.rebuild

    def timed() -> None:
        ti.sync()
        t0 = time.perf_counter()
        rebuild()
        ti.sync()
        spent.append(time.perf_counter() - t0)

    sim.rebuild = timed
    return spent


def spread(cost: dict[int, float]) -> str:
    """'<largest / smallest> (at N1 over N2)' of a cost per particle, NaN entries left out."""
    known = {n: c for n, c in cost.items() if np.isfinite(c)}
    if not known:
        return "n/a (no rebuild happened)"
    worst, cheapest = max(known, key=known.get), min(known, key=known.get)
    return f"{known[worst] / known[cheapest]:.2f} (at {worst:,} balls over {cheapest:,})"

if __name__ == "__main__":
    main()
