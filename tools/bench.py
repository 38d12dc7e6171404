"""Benchmark the full DEM step on a dense packing.

Builds N balls (radii uniform in [0.9, 1.6] mm, Table 1 ball-ball parameters,
local damping 0.7, gravity, dt = 1e-6 s) in a box of six facets by radius
expansion to porosity ~0.40, settles it under gravity, then times a fixed
number of full steps (neighbours, contacts with history and rolling
resistance, facets, integration). Prints where the time goes; the last line is
``particle-steps/s: <number> ...``.

    python tools/bench.py [--n 14000] [--steps 2000] [--arch cpu] [--precision f64]
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import time

import numpy as np

from tdem.apparatus.bed import build_bed
from tdem.config import ARCHES, PRECISIONS, WAIT_POLICIES, SimulationConfig

# What the other tools read of a bench run's printed output (tools/precision.py, liggghts_speed.py,
# gpu_check.py run it in a process of its own: Taichi holds one arch and real type per process).
FIGURES = {
    "rate": r"^particle-steps/s: *([0-9.eE+-]+)",
    "detail": r"^particle-steps/s: *\S+ *(.*)$",
    "best": r"^best chunk: *([0-9.eE+-]+)",
    "step_ms": r"^per step ([0-9.]+) ms",
    "solver_mb": r"^solver arrays: ([0-9.]+) MB",
    "gb_per_million": r"^solver arrays: .*\(([0-9.]+) GB per million",
    "machine": r"^machine: (.*)$",
}


def figures(output: str) -> dict[str, str]:
    """The FIGURES a bench run printed in ``output``, by name (the last of each); one not printed is left out."""
    found = {}
    for name, pattern in FIGURES.items():
        matches = re.findall(pattern, output, flags=re.M)
        if matches:
            found[name] = matches[-1].strip()
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=14000, help="number of balls")
    parser.add_argument("--steps", type=int, default=2000, help="timed steps")
    parser.add_argument("--settle", type=int, default=3000, help="settling steps before timing")
    parser.add_argument("--arch", default="cpu", choices=ARCHES)
    parser.add_argument("--precision", default=SimulationConfig().precision, choices=PRECISIONS,
                        help="the solver's real type (simulation.precision)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--threads", type=int, default=None, help="CPU threads (default: all cores)")
    parser.add_argument("--wait-policy", default=SimulationConfig().wait_policy, choices=WAIT_POLICIES,
                        help="how the workers wait for each other (simulation.wait_policy)")
    parser.add_argument("--shuffle", action="store_true",
                        help="give the balls in a random order (tdem.solver.reorder moves them into cell order)")
    parser.add_argument("--no-reorder", action="store_true",
                        help="keep the balls in the order given (neighbors.reorder = false: what a random order costs)")
    parser.add_argument("--chunks", type=int, default=10, help="timed chunks; the median and the best are reported")
    parser.add_argument("--profile", action="store_true",
                        help="also print Taichi's kernel profiler table for the timed steps (device time per task; "
                             "with --wait-policy passive each phase of the step is a task of its own)")
    args = parser.parse_args()

    from tdem.solver import awake, runtime

    arch = runtime.init(args.arch, precision=args.precision, threads=args.threads, profile=args.profile)
    with awake.kept_awake(args.wait_policy, arch, args.threads):
        timed_run(args)


def timed_run(args) -> None:
    import taichi as ti

    sim, box, compile_s, prep_s = build_bed(args.n, args.seed, args.settle, args.shuffle, not args.no_reorder,
                                                  args.wait_policy)

    n = args.n
    contacts_pp = 2.0 * sim.contact_count() / n
    rebuilds0 = sim.search.rebuild_count
    # Timed in chunks: this VM's speed drifts, so the best chunk (and the median)
    # say more than one long mean. Rebuilds fall where they fall, inside chunks.
    chunks = max(1, args.chunks)
    per_chunk = max(1, args.steps // chunks)
    chunk_s = []
    if args.profile:
        ti.profiler.clear_kernel_profiler_info()
    for _ in range(chunks):
        ti.sync()
        t0 = time.perf_counter()
        sim.step(per_chunk)
        ti.sync()
        chunk_s.append(time.perf_counter() - t0)
    wall = float(np.median(chunk_s)) * chunks
    best = min(chunk_s) * chunks
    args.steps = per_chunk * chunks
    rebuilds = sim.search.rebuild_count - rebuilds0
    if args.profile:
        ti.profiler.print_kernel_profiler_info("count")

    # Per-kernel cost, timed one launch at a time (includes launch overhead).
    reps = 50

    def timed(fn) -> float:
        ti.sync()
        start = time.perf_counter()
        for _ in range(reps):
            fn()
        ti.sync()
        return (time.perf_counter() - start) / reps * 1e3

    state_copy = sim.state.to_arrays()
    kernel_ms = timed(sim.launch_step)
    rebuild_ms = timed(sim.rebuild)
    sim.restore(state_copy)
    import resource

    peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0

    step_ms = wall / args.steps * 1e3
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, arch={args.arch}, "
          f"precision {args.precision}, wait policy {args.wait_policy}")
    rows = sim.state.slots.rows()
    print(f"balls: {n}, box {box * 1e3:.1f} mm, slot capacity/ball {sim.state.slots.capacity / n:.2f} (rows hold "
          f"{rows.mean():.2f} on average, {rows.max()} at most), contacts per particle {contacts_pp:.2f}")
    print(f"compile + first step: {compile_s:.1f} s; expansion + settling: {prep_s:.1f} s; balls moved into cell "
          f"order {sim.reorderer.reorders} times ({'given shuffled' if args.shuffle else 'given in lattice order'})")
    print(f"per step {step_ms:.3f} ms (median of {chunks} chunks; best {best / args.steps * 1e3:.3f} ms) over "
          f"{args.steps} steps, {rebuilds} rebuilds")
    runs = "team launches" if sim.team else "graph launches"
    print(f"  one direct launch of the one-step kernel (Python argument handling included; the timed steps ran as "
          f"{runs}) {kernel_ms:.3f} ms, "
          f"one rebuild {rebuild_ms:.3f} ms (amortised {rebuild_ms * rebuilds / args.steps:.3f} ms/step)")
    device_mb = sim.device_bytes() / 2**20
    print(f"solver arrays: {device_mb:.1f} MB ({device_mb / n * 1e6 / 1024:.2f} GB per million balls); "
          f"peak resident memory of the process {peak_rss_mb:.0f} MB (Python and the Taichi runtime included)")
    print(f"best chunk: {n * args.steps / best:.3e} particle-steps/s")
    print(f"particle-steps/s: {n * args.steps / wall:.3e}  (N={n}, contacts/particle={contacts_pp:.2f}, "
          f"arch={args.arch}, median chunk)")


if __name__ == "__main__":
    main()
