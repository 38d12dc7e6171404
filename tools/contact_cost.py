"""Where the contact loop's time goes: the step timed with parts of the contact law taken out.

Each variant runs in a process of its own, on the bench's bed (tools/bench.py: radii 0.9-1.6 mm,
Table 1 ball-ball law, six walls, settled under the full law), then the law is swapped for the
variant (its kernels compiled anew) and the step timed. The figure is the fastest launch of the
step's contact loop (Taichi's kernel profiler: its task with the most time), the least disturbed
by this VM's drift; the variants are taken in turn ``--rounds`` times and each reported as the
median of its rounds, and as a share of the full law's time. A variant is not physics: it only
says what a part costs.

- ``full``: the law as it is (tdem.solver.laws.rrlinear).
- ``fixed-constants``: the deformability constants (kn, ks, damping, rolling stiffness: two
  divisions and a root a contact) of one fixed pair of mean balls, folded at compile time.
- ``plain-rotation``: the shear spring and rolling moment carried into the new contact plane
  without restoring their magnitude (a division and a root each).
- ``normal-only``: the normal spring and dashpot alone; the history is read and written back
  unchanged. What is left is the list walk, the geometry and the loads and stores.

The last line: ``contact loop, full law <ms> ms: ...`` with each variant's share.

    python tools/contact_cost.py [--n 14000] [--rounds 2] [--steps 2000]
"""

# No `from __future__ import annotations`: Taichi reads a ti.func's annotations as objects.
import argparse
import contextlib
import io
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

VARIANTS = ("full", "fixed-constants", "plain-rotation", "normal-only")
# A row of Taichi's kernel profiler table: [ share% total count | min avg max ms] name.
ROW = re.compile(r"^\[\s*([0-9.]+)%\s+[0-9.]+ s\s+\d+x \|\s+([0-9.]+)\s+([0-9.]+)\s+[0-9.]+ ms\] (\S+)", re.M)


def patch(variant: str) -> None:
    """Swap the registered rrlinear law (tdem.solver.laws.LAWS) for ``variant``; kernels compiled after
    this take it."""
    import taichi as ti

    from tdem.solver import laws

    vec3 = ti.math.vec3
    full = laws.LAWS["rrlinear"]
    constants, evaluate = full.constants, full.evaluate
    if variant == "fixed-constants":
        @ti.func
        def constants(params: ti.template(), family: ti.i32, radius_1: float, radius_2: float, mass_1: float,
                      mass_2: float):
            return laws.rrlinear_constants(params, family, 1.25e-3, 1.25e-3, 2.2e-5, 2.2e-5)
    elif variant == "plain-rotation":
        @ti.func
        def carry(stored: vec3, normal: vec3, twist_angle: float) -> vec3:
            carried = stored - stored.dot(normal) * normal
            return carried + twist_angle * normal.cross(carried)

        laws.carry_into_plane = carry  # looked up by name when the law compiles
    elif variant == "normal-only":
        @ti.func
        def evaluate(c, overlap: float, normal: vec3, rel_velocity: vec3, rel_spin: vec3, mean_spin: vec3,
                     shear_old: vec3, roll_old: vec3, was_active: ti.i32, dt: float):
            spring, damping = laws.linear_normal(c, overlap, rel_velocity.dot(normal))
            return laws.ContactResult(force=(spring + damping) * normal, moment=vec3(0.0), shear_spring=shear_old,
                                      roll_moment=roll_old, normal_spring=spring, sliding=0)
    laws.LAWS["rrlinear"] = laws.Law(constants, evaluate, full.normal_stiffness)


def child(args) -> None:
    """One variant: build and settle the bed under the full law, swap the law in, time the step."""
    import taichi as ti

    from tdem.apparatus.bed import build_bed
    from tdem.solver import runtime, simulation, step

    runtime.init("cpu", profile=True)
    # One parallel loop a phase ("passive"), so that the profiler times the contact loop on its own.
    sim, _, _, _ = build_bed(args.n, 1, args.settle, wait_policy="passive")
    patch(args.child)
    step.step_kernel.cache_clear()
    simulation.step_graphs.cache_clear()
    sim.step(1)  # compiles the variant
    ti.sync()
    ti.profiler.clear_kernel_profiler_info()
    sim.step(args.steps)
    ti.sync()
    table = io.StringIO()
    with contextlib.redirect_stdout(table):
        ti.profiler.print_kernel_profiler_info("count")
    rows = [(float(share), float(low), name) for share, low, _, name in ROW.findall(table.getvalue())
            if name.startswith("step_kernel")]
    _, low, name = max(rows)
    print(f"contact loop: {low:.4f} ms ({name}), {2.0 * sim.contact_count() / args.n:.2f} contacts a ball")


def run_variant(variant: str, args) -> float:
    command = [sys.executable, str(Path(__file__).resolve()), "--child", variant, "--n", str(args.n), "--steps",
               str(args.steps), "--settle", str(args.settle)]
    done = subprocess.run(command, capture_output=True, text=True)
    found = re.findall(r"^contact loop: ([0-9.]+) ms", done.stdout, flags=re.M)
    if done.returncode != 0 or not found:
        sys.exit(f"contact_cost: {variant} failed:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}")
    print(f"  {variant}: {done.stdout.strip().splitlines()[-1]}", flush=True)
    return float(found[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=14000, help="number of balls")
    parser.add_argument("--rounds", type=int, default=2, help="runs per variant, taken in turn")
    parser.add_argument("--steps", type=int, default=2000, help="timed steps a run")
    parser.add_argument("--settle", type=int, default=3000, help="settling steps before timing")
    parser.add_argument("--child", choices=VARIANTS, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return
    times: dict[str, list[float]] = {v: [] for v in VARIANTS}
    for r in range(args.rounds):
        print(f"round {r + 1}", flush=True)
        for variant in VARIANTS if r % 2 == 0 else VARIANTS[::-1]:
            times[variant].append(run_variant(variant, args))
    full = float(np.median(times["full"]))
    shares = ", ".join(f"{v} {float(np.median(times[v])):.3f} ms ({float(np.median(times[v])) / full:.2f})"
                       for v in VARIANTS[1:])
    print(f"contact loop, full law {full:.3f} ms (fastest launch, median of {args.rounds} rounds): {shares}")


if __name__ == "__main__":
    main()
