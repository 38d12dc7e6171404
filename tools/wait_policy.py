"""Which ``simulation.wait_policy`` pays on this machine: the policies alternated on one bed.

How Taichi's CPU workers wait for each other decides much of a step on some machines:
``"spin"`` (the default; tdem.solver.step) runs each run of steps in one launch by a team of
workers that spin, then yield, at the barriers between the step's phases; ``"passive"`` launches
each phase as a parallel loop of Taichi's pool, whose workers sleep between loops and must be
woken twice a step; ``"active"`` is ``"passive"`` with a spinning helper at ``SCHED_IDLE`` on
each core (tdem.solver.awake), so that a core never idles. On a virtual machine whose idle vCPUs
halt at once a wake-up waits for the host; on a kernel whose scheduler groups tasks by session
(``/proc/sys/kernel/sched_autogroup_enabled`` = 1) the helpers may take cycles from the run. Nothing
tells tdem which machine it is on, so this script measures it: it builds the bench's bed once
(tdem.apparatus.bed: radii 0.9-1.6 mm, Table 1 ball-ball law, six walls), then times chunks of
steps with each policy in turn, --rounds times, so all see the same minutes of the machine. With
``--busy N`` it also keeps N processes spinning at normal priority while it times, to show what
each policy does on cores that other work wants. It prints the machine's facts, each chunk, the
helpers' scheduling class and autogroup beside the run's, and the median of each policy. The last
line: ``spin/passive: <ratio> ...`` (above 1: spin is faster here).

    python tools/wait_policy.py [--n 14000] [--rounds 5] [--steps 1000] [--settle 3000] [--busy 0]
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from tdem.apparatus.bed import build_bed

SETTLE_S = 0.3  # helpers start a bare interpreter and lower themselves to SCHED_IDLE (tens of ms)


def read(path: str) -> str:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return "n/a"


def cpu_model() -> str:
    for line in read("/proc/cpuinfo").splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def scheduling(pid: int) -> str:
    """A process's scheduling class, session and autogroup, as Linux reports them."""
    names = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_BATCH", "SCHED_IDLE") if hasattr(os, n)}
    policy = names.get(os.sched_getscheduler(pid), str(os.sched_getscheduler(pid)))
    return f"{policy}, session {os.getsid(pid)}, {read(f'/proc/{pid}/autogroup')}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=14000, help="number of balls")
    parser.add_argument("--rounds", type=int, default=5, help="timed chunks per policy, taken in turn")
    parser.add_argument("--steps", type=int, default=1000, help="steps a chunk")
    parser.add_argument("--settle", type=int, default=3000, help="settling steps before timing")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--threads", type=int, default=None, help="CPU threads (default: all cores)")
    parser.add_argument("--busy", type=int, default=0, help="processes kept spinning while timing (other work)")
    args = parser.parse_args()
    if min(args.n, args.rounds, args.steps) < 1 or args.settle < 0:
        parser.error("--n, --rounds and --steps need positive values, --settle one of at least 0")

    from tdem.solver import awake, runtime

    print(f"machine: {cpu_model()}, {len(os.sched_getaffinity(0))} cores, kernel {platform.release()}")
    print(f"sched_autogroup_enabled: {read('/proc/sys/kernel/sched_autogroup_enabled')}; "
          f"guest_halt_poll_ns: {read('/sys/module/haltpoll/parameters/guest_halt_poll_ns')}; "
          f"cpuidle driver: {read('/sys/devices/system/cpu/cpuidle/current_driver')}")
    runtime.init("cpu", threads=args.threads)
    sim, *_ = build_bed(args.n, args.seed, args.settle)
    for policy in ("passive", "spin"):  # warm: no chunk pays a compile
        sim.set_wait_policy(policy)
        sim.step(args.steps)
    print(f"run: {scheduling(os.getpid())}")

    from tdem.config import WAIT_POLICIES
    from tdem.solver import step

    policies = [p for p in WAIT_POLICIES
                if (p != "active" or awake.supported()) and (p != "spin" or step.team_ready())]
    print(f"policies timed: {', '.join(policies)} (spin needs x86-64 Linux, active Linux)")
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)]
    if busy:
        print(f"{args.busy} processes spinning at normal priority beside the run")
    rate: dict[str, list[float]] = {policy: [] for policy in policies}
    try:
        timed_rounds(args, sim, rate)
    finally:
        for proc in busy:
            proc.kill()
            proc.wait()

    median = {policy: float(np.median(values)) for policy, values in rate.items()}
    for policy, value in median.items():
        print(f"{policy:>7}: median {value / 1e6:.2f} M particle-steps/s "
              f"(range {min(rate[policy]) / 1e6:.2f}-{max(rate[policy]) / 1e6:.2f})")
    if "active" in median:
        print(f"active/passive: {median['active'] / median['passive']:.2f}")
    if "spin" in median:
        print(f"spin/passive: {median['spin'] / median['passive']:.2f} (median of {args.rounds} alternated rounds, "
              f"{args.n} balls{f', {args.busy} busy processes' if busy else ''})")


def timed_rounds(args, sim, rate: dict[str, list[float]]) -> None:
    import taichi as ti

    from tdem.solver import awake

    for round_ in range(args.rounds):
        for policy in rate:
            sim.set_wait_policy(policy)
            with awake.kept_awake(policy, "cpu", args.threads) as helpers:
                time.sleep(SETTLE_S if helpers else 0.0)
                if round_ == 0:
                    for helper in helpers:
                        print(f"helper: {scheduling(helper.pid)}")
                ti.sync()
                start = time.perf_counter()
                sim.step(args.steps)
                ti.sync()
                rate[policy].append(args.n * args.steps / (time.perf_counter() - start))
            print(f"round {round_ + 1} {policy:>7}: {rate[policy][-1] / 1e6:.2f} M particle-steps/s", flush=True)


if __name__ == "__main__":
    main()
