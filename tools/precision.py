"""What ``simulation.precision = "mixed"`` buys on this machine: the two precisions alternated.

Taichi holds one real type per process, so each precision runs tools/bench.py in a process of
its own (the bench's bed: radii 0.9-1.6 mm, Table 1 ball-ball law, six walls), taking turns
--rounds times so that both see the same minutes of the machine (this VM's speed drifts by
20-40 % from one minute to the next). It prints each run's rate and solver memory, the median of
each precision, and the ratio of each adjacent pair. The last line:
``mixed/f64: <ratio> ...`` (above 1: mixed is faster here).

    python tools/precision.py [--n 14000] [--rounds 3] [--arch cpu] [--bench-args "--steps 2000"]
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np

from bench import figures  # tools/bench.py, beside this script
from tdem.config import ARCHES, PRECISIONS

BENCH = Path(__file__).resolve().parent / "bench.py"


def bench(precision: str, args) -> tuple[float, float, str]:
    """One tools/bench.py run: (particle-steps/s, solver GB per million balls, its machine line)."""
    command = [sys.executable, str(BENCH), "--n", str(args.n), "--arch", args.arch, "--precision", precision,
               *shlex.split(args.bench_args)]
    done = subprocess.run(command, capture_output=True, text=True)
    found = figures(done.stdout)
    if done.returncode != 0 or not {"rate", "gb_per_million", "machine"} <= found.keys():
        sys.exit(f"precision: {shlex.join(command)} failed:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}")
    return float(found["rate"]), float(found["gb_per_million"]), found["machine"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=14000, help="number of balls")
    parser.add_argument("--rounds", type=int, default=3, help="runs per precision, taken in turn")
    parser.add_argument("--arch", default="cpu", choices=ARCHES)
    parser.add_argument("--bench-args", default="", help="more flags for tools/bench.py, e.g. \"--steps 4000\"")
    args = parser.parse_args()

    rates: dict[str, list[float]] = {p: [] for p in PRECISIONS}
    memory: dict[str, float] = {}
    for r in range(args.rounds):
        # Each round starts with the precision the last one ended on, so neither always goes first.
        for precision in PRECISIONS if r % 2 == 0 else PRECISIONS[::-1]:
            rate, gb, machine = bench(precision, args)
            rates[precision].append(rate)
            memory[precision] = gb
            print(f"round {r + 1}, {machine}: {rate / 1e6:.2f} M particle-steps/s, {gb:.2f} GB per million balls",
                  flush=True)
    ratios = [m / f for m, f in zip(rates["mixed"], rates["f64"])]
    for precision in PRECISIONS:
        values = np.array(rates[precision]) / 1e6
        print(f"{precision}: median {np.median(values):.2f} M particle-steps/s "
              f"({values.min():.2f}-{values.max():.2f}), "
              f"solver arrays {memory[precision]:.2f} GB per million balls")
    print(f"mixed/f64: {np.median(ratios):.2f} (rounds {', '.join(f'{x:.2f}' for x in ratios)}); "
          f"memory {memory['mixed'] / memory['f64']:.2f} of f64's  (N={args.n}, arch={args.arch})")


if __name__ == "__main__":
    main()
