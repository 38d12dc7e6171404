"""tdem on a GPU, in one run that fits a short device budget; prints one markdown table.

This runs, in order,
each in its own process and each under what is left of ``--budget`` seconds:
``tools/bench.py --arch ARCH --precision P --n N`` for every size and each of
``--precisions`` (the goal: at least 2e9 particle-steps/s at 1 M balls or more
on one H100), then the paper case (``tdem run configs/vddcss.toml`` with
``simulation.arch = ARCH``, generation to ``--paper-strain`` shear; the goal:
under a minute to 40 %) in each precision, with its wall time per stage. A step that runs
out of time, or fails, is a row that says so, and
the table is printed all the same. Nothing is written outside ``--out``.

    python tools/gpu_check.py [--arch cuda] [--sizes 14000,1000000,4000000] [--precisions f64,mixed]
                              [--paper-strain 0.40] [--budget 540] [--out runs/gpu_check]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
import tomllib
from pathlib import Path

from bench import figures  # tools/bench.py, beside this script
from tdem.config import ARCHES, PRECISIONS

ROOT = Path(__file__).resolve().parent.parent
# A size's settling and timed steps: enough for a settled bed and a steady rate, few enough that the
# largest bed's steps fit beside its build (the lattice and the first compile take most of a minute).
SETTLE_STEPS = 1500
TIMED_STEPS = 1000
MIN_SECONDS = 30  # a step left with less than this is not started
PAPER = "configs/vddcss.toml"


def shear_stage(config: str) -> int:
    """The index of the config's shear stage (what --set stages.N.target_strain addresses)."""
    stages = tomllib.loads((ROOT / config).read_text())["stages"]
    return next(i for i, stage in enumerate(stages) if stage["kind"] == "shear")


def run(command: list[str], seconds: float) -> tuple[str, str]:
    """(output, '' or why it has none): ``command`` run from the repository root for at most ``seconds``."""
    try:
        done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=seconds)
    except subprocess.TimeoutExpired as error:
        out = error.stdout.decode() if isinstance(error.stdout, bytes) else (error.stdout or "")
        return out, f"over its {seconds:.0f} s"
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no message"])[-1]
        return done.stdout, f"exit {done.returncode}: {last}"
    return done.stdout, ""


def bench_row(output: str, why: str, n: int, precision: str) -> str:
    found = figures(output)
    if why or not {"rate", "best", "step_ms", "solver_mb"} <= found.keys():
        return f"| bench, {n:,} balls, {precision} | {why or 'no rate printed'} | | |"
    return (f"| bench, {n:,} balls, {precision} | {float(found['rate']):.3e} particle-steps/s (best chunk "
            f"{float(found['best']):.3e}) | {found['step_ms']} ms a step | {found['solver_mb']} MB |")


def paper_rows(out: Path, why: str, strain: float, precision: str) -> list[str]:
    """A row for each stage the paper case's run finished (its results' /series stage_* attributes)."""
    rows = []
    try:
        import h5py

        with h5py.File(out / "results.h5", "r") as f:
            attrs = f["series"].attrs
            stages = list(zip(attrs["stage_names"], attrs["stage_seconds"], attrs["stage_steps"]))
    except (OSError, KeyError):
        stages = []
    for name, seconds, steps in stages:
        rate = steps / max(seconds, 1e-9)
        rows.append(f"| paper case, {precision}, {name} | {seconds:.1f} s | {int(steps):,} steps "
                    f"({rate:.0f} steps/s) | |")
    if stages and not why:
        total = sum(seconds for _, seconds, _ in stages)
        rows.append(f"| paper case, {precision}, all stages to {strain:.1%} shear | {total:.1f} s | | |")
    if why or not stages:
        rows.append(f"| paper case, {precision}, to {strain:.1%} shear | {why or 'no stage finished'} | | |")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arch", default="cuda", choices=ARCHES)
    parser.add_argument("--sizes", default="14000,1000000,4000000", help="comma-separated ball counts")
    parser.add_argument("--precisions", default=",".join(PRECISIONS),
                        help=f"comma-separated simulation.precision values, each of {PRECISIONS}")
    parser.add_argument("--paper-strain", type=float, default=0.40, help="shear strain the paper case runs to; "
                        "0 leaves the paper case out")
    parser.add_argument("--budget", type=float, default=540.0,
                        help="seconds for everything (default 540: inside a 10-minute command)")
    parser.add_argument("--out", default="runs/gpu_check", help="the paper case's run directory")
    args = parser.parse_args()
    precisions = [p for p in args.precisions.split(",") if p]
    if not precisions or any(p not in PRECISIONS for p in precisions):
        parser.error(f"--precisions takes values of {PRECISIONS}, got {args.precisions!r}")

    deadline = time.monotonic() + args.budget
    rows = []
    sizes = [int(s) for s in args.sizes.split(",") if s]
    for n in sizes:
        for precision in precisions:
            left = deadline - time.monotonic()
            if left < MIN_SECONDS:
                rows.append(f"| bench, {n:,} balls, {precision} | not started: the budget was spent | | |")
                continue
            output, why = run([sys.executable, "tools/bench.py", "--arch", args.arch, "--precision", precision,
                               "--n", str(n), "--settle", str(SETTLE_STEPS), "--steps", str(TIMED_STEPS)], left)
            rows.append(bench_row(output, why, n, precision))
            print(rows[-1], flush=True)
    for precision in precisions if args.paper_strain > 0 else ():
        left = deadline - time.monotonic()
        if left < MIN_SECONDS:
            rows.append(f"| paper case, {precision} | not started: the budget was spent | | |")
            continue
        out = ROOT / args.out / precision
        _, why = run([sys.executable, "-m", "tdem.cli", "run", PAPER, "--out", str(out), "--overwrite",
                      "--set", f"simulation.arch={args.arch}", "--set", f"simulation.precision={precision}",
                      "--set", f"stages.{shear_stage(PAPER)}.target_strain={args.paper_strain}"], left)
        rows += paper_rows(out, why, args.paper_strain, precision)
    print(f"\narch {args.arch}, budget {args.budget:.0f} s, {time.monotonic() - deadline + args.budget:.0f} s used")
    print("| what | rate or wall time | per step or steps | solver arrays |")
    print("|---|---|---|---|")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
