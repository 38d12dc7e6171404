"""Keeping the CPU's cores awake while Taichi's worker threads wait (``simulation.wait_policy = "active"``).

With ``wait_policy = "passive"`` (and "active") each phase of the step is a parallel loop of
Taichi's CPU thread pool, whose workers sleep on a condition variable until the next loop: every
worker is put to sleep and woken twice a step, thousands of times a second. A core left with
nothing to run goes idle, and on a virtual machine an idle vCPU may halt: the next wake-up then
waits for the host to schedule that vCPU again, tens to hundreds of microseconds. OpenMP runtimes
spin a while before they sleep (``OMP_WAIT_POLICY=active``) and MPI ranks poll busily, so their
cores never idle between loops; Taichi's pool has no such setting. The default, ``"spin"``, does
without the pool's sleeps altogether (tdem.solver.step: a team of workers a run of steps).

``wait_policy = "active"`` keeps one helper process per worker thread spinning
at ``SCHED_IDLE``, Linux's lowest scheduling class, so that a core never idles.
It pays only where an idle core is slow to wake and the scheduler really gives
the helpers nothing but idle time; where either fails, the helpers cost (see the
performance docs: ``tools/wait_policy.py`` measures the policies on the machine at hand).

The helpers stay in the run's session: Linux's scheduler autogroups (on by
default in Ubuntu's and Fedora's kernels) group tasks by session and share the
CPU fairly between groups before a task's class counts, so a helper in a session
of its own would compete with the whole run as an equal. Each is put in its own
process group instead, and ignores SIGINT, so a Ctrl-C at the terminal reaches
only the run, which stops them. They do no work a run depends on (results are
the same bit for bit with either policy); they end with the run, and on their
own when the process that started them is gone. Nothing is started off Linux
or on a GPU arch.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from collections.abc import Iterator

from tdem.config import WAIT_POLICIES

# A helper: the lowest scheduling class, then spin until the parent is gone
# (checked every few milliseconds; a SIGKILLed run reparents its helpers).
_SPIN = """
import os, signal, sys
signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C is the run's to handle
parent = int(sys.argv[1])
try:
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
except OSError:
    sys.exit(0)  # never spin at normal priority
while os.getppid() == parent:
    for _ in range(100000):
        pass
"""
STOP_TIMEOUT_S = 5.0  # a helper that does not end on SIGTERM this soon is killed


def supported() -> bool:
    """True where helpers can run at SCHED_IDLE (Linux)."""
    return sys.platform.startswith("linux") and hasattr(os, "SCHED_IDLE")


def worker_count(threads: int | None = None) -> int:
    """Taichi's CPU worker threads: ``threads``, or the cores this process may run on."""
    if threads:
        return threads
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


@contextlib.contextmanager
def kept_awake(policy: str, arch: str, threads: int | None = None) -> Iterator[list[subprocess.Popen]]:
    """Keep ``worker_count(threads)`` cores from idling while the block runs (policy "active", arch
    "cpu", Linux); yields the helper processes (none otherwise) and stops them on the way out."""
    if policy not in WAIT_POLICIES:
        raise ValueError(f"wait_policy must be one of {WAIT_POLICIES}, got {policy!r}")
    helpers: list[subprocess.Popen] = []
    if policy == "active" and arch == "cpu" and supported():
        for _ in range(worker_count(threads)):
            # The run's session (so its autogroup, where SCHED_IDLE ranks below the run's threads),
            # their own process group (out of the terminal's foreground group).
            helpers.append(subprocess.Popen([sys.executable, "-I", "-S", "-c", _SPIN, str(os.getpid())],
                                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                            stderr=subprocess.DEVNULL, process_group=0))
    try:
        yield helpers
    finally:
        for helper in helpers:
            helper.terminate()
        for helper in helpers:
            try:
                helper.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                helper.kill()
                helper.wait()
