"""simulation.wait_policy (tdem.solver.awake): helpers that keep idle cores from halting, and that never outlive their run."""

import os
import signal
import subprocess
import sys
import time

import pytest

from tdem.solver import awake
from tdem.config import ConfigError, load_text

pytestmark = pytest.mark.skipif(not awake.supported(), reason="SCHED_IDLE helpers run on Linux only")

WAIT_S = 10.0  # generous: a helper starts a bare Python interpreter (tens of ms here)


def _gone(pid: int) -> bool:
    """True when ``pid`` has exited (a zombie left for a parent that does not reap counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def _wait_for(condition, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.02)


def test_active_policy_keeps_one_lowest_priority_helper_per_worker_and_stops_them():
    with awake.kept_awake("active", "cpu", threads=2) as helpers:
        assert len(helpers) == 2
        pids = [h.pid for h in helpers]
        for pid in pids:
            # The helper lowers itself before it spins; it never spins at normal priority.
            _wait_for(lambda: os.sched_getscheduler(pid) == os.SCHED_IDLE, f"helper {pid} not at SCHED_IDLE")
            assert not _gone(pid)
    for helper in helpers:
        assert helper.returncode is not None
    assert all(_gone(pid) for pid in pids)


def _autogroup(pid: int) -> str:
    """``/autogroup-N nice K`` (or "" where the kernel has no autogroups)."""
    try:
        with open(f"/proc/{pid}/autogroup") as f:
            return f.read().strip()
    except OSError:
        return ""


def test_helpers_share_the_runs_session_and_autogroup_but_not_its_process_group():
    """A helper in a session of its own is an autogroup of its own, which the scheduler gives an
    equal share of the CPU however low its class: it must be in the run's session (so its
    autogroup, at the run's nice), at SCHED_IDLE, and out of the terminal's foreground process
    group with SIGINT ignored (a Ctrl-C is the run's)."""
    with awake.kept_awake("active", "cpu", threads=2) as helpers:
        for helper in helpers:
            pid = helper.pid
            _wait_for(lambda: os.sched_getscheduler(pid) == os.SCHED_IDLE, f"helper {pid} not at SCHED_IDLE")
            assert os.getsid(pid) == os.getsid(0)
            assert _autogroup(pid) == _autogroup(os.getpid())
            assert os.getpgid(pid) == pid != os.getpgid(0)
            # SigIgn in /proc/PID/status: the mask of ignored signals; SIGINT is bit 2 - 1.
            _wait_for(lambda: _ignored(pid) & (1 << (signal.SIGINT - 1)), f"helper {pid} does not ignore SIGINT")
            os.kill(pid, signal.SIGINT)
        time.sleep(0.2)
        assert not any(_gone(h.pid) for h in helpers)


def _ignored(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1], 16) for line in f if line.startswith("SigIgn:"))


def test_one_helper_per_core_by_default():
    assert awake.worker_count() == len(os.sched_getaffinity(0))
    assert awake.worker_count(3) == 3


@pytest.mark.parametrize("policy, arch", [("passive", "cpu"), ("active", "vulkan"), ("active", "cuda")])
def test_no_helper_for_the_passive_policy_or_a_gpu_arch(policy, arch):
    with awake.kept_awake(policy, arch) as helpers:
        assert helpers == []


def test_helpers_stop_when_the_block_raises():
    with pytest.raises(RuntimeError, match="stage failed"):
        with awake.kept_awake("active", "cpu", threads=1) as helpers:
            pid = helpers[0].pid
            raise RuntimeError("stage failed")
    assert _gone(pid)


def test_helpers_end_on_their_own_when_the_run_is_killed():
    """A run killed outright (SIGKILL: no finally block runs) leaves no helper spinning."""
    code = ("import os, signal, sys\n"
            "from tdem.solver import awake\n"
            "with awake.kept_awake('active', 'cpu', threads=2) as helpers:\n"
            "    print(' '.join(str(h.pid) for h in helpers), flush=True)\n"
            "    os.kill(os.getpid(), signal.SIGKILL)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == -9, proc.stderr
    pids = [int(p) for p in proc.stdout.split()]
    assert len(pids) == 2
    for pid in pids:
        _wait_for(lambda: _gone(pid), f"helper {pid} still running after its run was killed")


def test_an_unknown_policy_is_refused_naming_the_key():
    with pytest.raises(ConfigError, match=r"simulation\.wait_policy"):
        load_text('[simulation]\nwait_policy = "busy"\n[[balls]]\nposition = [0.0, 0.0, 0.0]\nradius = 1e-3\n')
    with pytest.raises(ValueError, match="wait_policy"):
        with awake.kept_awake("busy", "cpu"):
            pass
