"""How many balls a team's worker should take at a time (tdem.solver.step.CHUNK): chunk sizes alternated.

With ``wait_policy = "spin"`` the workers of a team take chunks of balls from a shared counter in
each phase of the step. Small chunks balance the phases; large ones keep each worker's writes (its
balls' sums, its partners' load entries) off the cache lines the other workers write. This script
builds the bench's bed once (tdem.apparatus.bed), compiles the team kernel for each chunk size, and
times them in turn, --rounds times, the order reversed every other round, so that every size sees
the same minutes of the machine. Each line gives a size's median rate; the last lines, each size's
median ratio to the first size over the rounds (above 1: faster than the first).

    python tools/team_chunk.py [--n 14000] [--chunks 64,256] [--rounds 20] [--work 2e6]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from tdem.apparatus.bed import build_bed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=14000, help="number of balls")
    parser.add_argument("--chunks", default="64,256", help="comma-separated chunk sizes; the first is the reference")
    parser.add_argument("--rounds", type=int, default=20, help="timed runs of each size, taken in turn")
    parser.add_argument("--work", type=float, default=2e6, help="particle-steps a timed run (steps = work / balls)")
    parser.add_argument("--settle", type=int, default=1500, help="settling steps before timing")
    args = parser.parse_args()
    chunks = [int(c) for c in args.chunks.split(",") if c.strip()]
    if not chunks or min(chunks) < 1 or min(args.n, args.rounds) < 1:
        parser.error("--chunks needs positive sizes, --n and --rounds positive values")

    from tdem.solver import runtime, step
    from tdem.solver.launch import launcher

    runtime.init("cpu")
    sim, *_ = build_bed(args.n, 1, args.settle, wait_policy="spin")
    if not sim.team:
        raise SystemExit("team_chunk: no team here (it needs the CPU of x86-64 Linux)")
    m = sim.model
    kernels = {c: launcher(step.team_kernel(m.law_key, sim.state.rings.kind, m.periodic, sim.team, c)) for c in chunks}
    steps = max(20, round(args.work / args.n))
    rates: dict[int, list[float]] = {c: [] for c in chunks}

    def run(chunk: int) -> float:
        sim._team = lambda: kernels[chunk]  # this process's team kernel of that chunk size
        start = time.perf_counter()
        sim.step(steps)
        return args.n * steps / (time.perf_counter() - start)

    for chunk in chunks:  # compiles each
        run(chunk)
    for round_ in range(args.rounds):
        for chunk in chunks if round_ % 2 == 0 else chunks[::-1]:
            rates[chunk].append(run(chunk))
    print(f"{args.n} balls, a team of {sim.team}, {steps} steps a run, {args.rounds} rounds")
    for chunk in chunks:
        values = rates[chunk]
        print(f"chunk {chunk}: median {np.median(values) / 1e6:.2f} M particle-steps/s "
              f"(range {min(values) / 1e6:.2f}-{max(values) / 1e6:.2f})")
    first = np.array(rates[chunks[0]])
    for chunk in chunks[1:]:
        print(f"chunk {chunk} / {chunks[0]}: {np.median(np.array(rates[chunk]) / first):.3f} (median of the rounds' ratios)")


if __name__ == "__main__":
    main()
