"""The step kernels: a step's phases, as one parallel loop each or as one team of CPU threads.

A step is three phases, each over the previous one's results: every ball's contacts (its listed
pairs, the planes, a smooth ring), writing its own sums and its partners' load entries; every
ball's gather and integration (and a smooth ring's block sums); the boundaries' motion, a few
hundred light iterations. ``step_kernel`` runs them as Taichi parallel loops, one step a launch.

On the CPU, Taichi hands each parallel loop to its thread pool, whose workers sleep on a condition
variable between loops: every worker is put to sleep and woken twice a step, and on a machine whose
idle cores are slow to wake (a virtual machine's halted vCPU waits for its host) that is most of a
step. ``team_kernel`` (``simulation.wait_policy = "spin"``) runs a whole run of steps in one
launch instead: one loop of one iteration a worker, each worker taking chunks of balls from a
shared counter, and the workers meeting at a barrier between phases, where a worker that arrives
first spins, then yields its core (``sched_yield``), until the last arrives, as OpenMP runtimes
and MPI ranks wait. Each ball's work is the same whichever worker does it, so results are the same
bit for bit as ``step_kernel``'s, for any number of workers.

A team's workers must run at once: a worker waits for the others at each barrier. Taichi's CPU
backend splits a loop of n iterations into max(ceil(n / threads), 512) consecutive ones a task,
so a loop of TEAM_SPAN iterations a worker gives each worker a task of its own, and the team is
never larger than Taichi's pool. ``team_ready`` checks once a process that the pool really runs
the tasks at once (a bounded wait), and the step falls back to ``step_kernel`` if not.
"""

import functools
import platform
import sys
from pathlib import Path

import taichi as ti

from tdem.solver import boundaries, contacts, integrate, periodic, runtime
from tdem.solver.storage import BALL_FORCE, BALL_TORQUE, F1, I1, I2, MASS, P1, P2, R1, R2, RADIUS, V2, V3, W, X
from tdem.solver.storage import V as VEL

vec3 = ti.math.vec3

TEAM_SPAN = 512  # Taichi's smallest CPU task (see above): one worker's iteration and 511 empty ones
CHUNK = 256  # balls a worker takes at a time: ~40 us of contacts, the most a phase can be out of balance.
# Against 64 (tools/team_chunk.py): 1.075 and 1.085 at 50,000 balls (fewer cache lines written by
# both workers), 0.98-1.13 at 14,000 (median 1.02 of six runs), 1.00 at 2,000; 1,024 against 256 1.01
# at 50,000.
SPINS = 2000  # atomic reads a waiting worker spins (tens of us) before it yields its core at each read
# The team's shared words, each on a cache line of its own (16 i32): arrivals at barriers,
# barriers passed, the contact and gather phases' next chunk.
ARRIVED, PASSED, NEXT_CONTACT, NEXT_GATHER = 0, 16, 32, 48
SYNC_WORDS = 64


@ti.func
def ball_loads(law_key: ti.template(), ring_kind: ti.template(), periodic_cell: ti.template(), px: P2, pv: V2,
               ps: R2, start: I1, count: I1, sv: V2, sl: V2, si: I2, fg: P2, fv: V3, fa: I2, near: I1, rv: P2, bv: V2,
               bi: I2, image: I1, cell: F1, ring_mass: R1, ball_count: ti.i32, facet_count: ti.i32,
               ring_count: ti.i32, grip_start: ti.i32, ring_height: ti.f64, ring_radius: ti.f64, dt: ti.f64,
               facet_velocity: P1, params: R2, control: F1, i: ti.i32):
    """Ball i's contacts for one step: its own sums in pv[BALL_FORCE/BALL_TORQUE, i], its listed
    partners' loads at their entries."""
    xi = px[X, i]
    vi = pv[VEL, i]
    wi = pv[W, i]
    ri = ps[RADIUS, i]
    mi = ps[MASS, i]
    force = vec3(0.0)
    torque = vec3(0.0)
    contacts.listed_contacts(law_key, periodic_cell, params, px, pv, ps, start, count, sv, sl, si, image, cell,
                             control, ball_count, grip_start, dt, i, xi, vi, wi, ri, mi, force, torque)
    boundaries.Planes.ball_contacts(law_key, params, fg, fv, fa, near, facet_velocity, facet_count, dt, i,
                                    xi, vi, wi, ri, mi, force, torque)
    if ti.static(ring_kind == boundaries.SmoothRings.kind):
        boundaries.SmoothRings.ball_contacts(law_key, params, rv, bv, bi, ring_mass, ring_count, ring_height,
                                             ring_radius, dt, i, xi, vi, wi, ri, mi, force, torque)
    pv[BALL_FORCE, i] = force
    pv[BALL_TORQUE, i] = torque


@ti.func
def move_boundaries(ring_kind: ti.template(), periodic_cell: ti.template(), serial: ti.template(), px: P2, pv: V2,
                    sl: V2, rev: I2, fg: P2, rv: P2, bv: V2, bi: I2, block: P2, cell: F1, motion: F1, pebble_offset: P1,
                    ring_mass: R1, grip_offset: P1, grip_cap: I1, ball_count: ti.i32, facet_count: ti.i32,
                    ring_count: ti.i32, pebbles_per_ring: ti.i32, grip_start: ti.i32, grip_count: ti.i32,
                    alpha: ti.f64, dt: ti.f64, facet_velocity: P1, ring_drive: P1, grip_shift: P1, control: F1):
    """The cell, planes, grips and rings after the balls have moved (a smooth ring's block sums made)."""
    if ti.static(periodic_cell):
        periodic.advance_cell(cell, control, dt)
    boundaries.Planes.advance(fg, facet_velocity, facet_count, dt)
    boundaries.CapGrips.advance(px, pv, fg, facet_velocity, grip_shift, grip_offset, grip_cap, motion, grip_start,
                                grip_count, serial)
    if ti.static(ring_kind == boundaries.PebbleRings.kind):
        boundaries.PebbleRings.advance(px, pv, rv, sl, rev, pebble_offset, ring_mass, motion, ball_count,
                                       ring_count, pebbles_per_ring, control, ring_drive, alpha, dt, serial)
    if ti.static(ring_kind == boundaries.SmoothRings.kind):
        boundaries.SmoothRings.move(rv, block, ring_mass, ball_count, ring_count, control, ring_drive, alpha, dt)


@functools.cache
def step_kernel(law_key: str, ring_kind: int, periodic_cell: bool = False):
    """The step kernel of a law key (tdem.solver.laws.family_laws), a ring kind (boundaries.RING_KINDS)
    and whether the balls are in a periodic cell (tdem.solver.periodic), built once per process
    (compile-time choices closed over, not template arguments: a compute graph takes only ndarrays
    and scalars).

    On the CPU the boundaries' loops after the gather (grips, rings, pebbles: at most a few
    thousand light iterations) run serially on the launching thread: handing a loop to Taichi's
    thread pool costs tens of microseconds, more than their work. On a GPU they stay parallel.
    """
    serial = runtime.active_arch() in (None, "cpu")

    @ti.kernel
    def step_kernel(# the State's arrays (State.step_arguments)
                    px: P2, pv: V2, ps: R2, motion: F1, start: I1, count: I1, sv: V2, sl: V2, si: I2, rev: I2,
                    fg: P2, fv: V3, fa: I2, near: I1, rv: P2, bv: V2, bi: I2, block: P2, image: I1, cell: F1,
                    # the Model's (Model.step_arguments)
                    pebble_offset: P1, ring_mass: R1, grip_offset: P1, grip_cap: I1,
                    ball_count: ti.i32, facet_count: ti.i32, ring_count: ti.i32, pebbles_per_ring: ti.i32,
                    grip_start: ti.i32, grip_count: ti.i32, ring_height: ti.f64, ring_radius: ti.f64, alpha: ti.f64,
                    dt: ti.f64,
                    # the Control's (Control.step_arguments)
                    facet_velocity: P1, ring_drive: P1, grip_shift: P1, params: R2, control: F1):
        """One time step of the whole model: contacts, gather and integration, boundary motion.

        Launched by name (Simulation.step_arguments: the three bundles' arguments; a graph takes
        only ndarrays and scalars), never by position.
        """
        for i in range(ball_count):
            ball_loads(law_key, ring_kind, periodic_cell, px, pv, ps, start, count, sv, sl, si, fg, fv, fa, near, rv,
                       bv, bi, image, cell, ring_mass, ball_count, facet_count, ring_count, grip_start, ring_height,
                       ring_radius, dt, facet_velocity, params, control, i)
        # Control values are read inside the loops that use them: a kernel-scope local
        # computed from an ndarray between two loops does not reach the second loop on
        # the SPIR-V backends (Vulkan, Metal): the whole launch then does nothing.
        integrate.gather_and_integrate(periodic_cell, px, pv, ps, sl, rev, motion, control, ball_count, alpha, dt)
        if ti.static(ring_kind == boundaries.SmoothRings.kind):
            for pair in range(boundaries.SmoothRings.pairs(ball_count, ring_count)):
                boundaries.SmoothRings.block_sum(bv, bi, block, ball_count, ring_count, pair)
        move_boundaries(ring_kind, periodic_cell, serial, px, pv, sl, rev, fg, rv, bv, bi, block, cell, motion,
                        pebble_offset, ring_mass, grip_offset, grip_cap, ball_count, facet_count, ring_count,
                        pebbles_per_ring, grip_start, grip_count, alpha, dt, facet_velocity, ring_drive, grip_shift,
                        control)

    return step_kernel


# --- the team ------------------------------------------------------------------------------------

def _libc():
    """sched_yield for a kernel to call, as ``_libc().tdem_yield()`` (Taichi's external function
    call, CPU only: native/yield.ll says why it is bitcode)."""
    from taichi.lang.source_builder import SourceBuilder

    lib = SourceBuilder()
    lib.bc = str(Path(__file__).with_name("native") / "yield.bc")
    lib.mode = "bc"
    return lib


@ti.func
def wait_for(sync: ti.template(), word: ti.i32, target: ti.i32, libc: ti.template(), zero: ti.i32):
    """Spin until sync[word] >= target, yielding the core after SPINS reads. ``zero`` is a launch
    argument: an atomic add of a constant 0 is folded into a plain load and hoisted out of the loop."""
    spins = 0
    while ti.atomic_add(sync[word], zero) < target:
        spins += 1
        if spins > SPINS:
            libc.tdem_yield()


@ti.func
def barrier(sync: ti.template(), team: ti.template(), passed: ti.i32, libc: ti.template(), zero: ti.i32):
    """The team's barrier number ``passed + 1`` (each worker counts the ones it passed): the last to
    arrive lets the others on."""
    if ti.atomic_add(sync[ARRIVED], 1) == team * (passed + 1) - 1:
        ti.atomic_add(sync[PASSED], 1)
    else:
        wait_for(sync, PASSED, passed + 1, libc, zero)


@functools.cache
def team_kernel(law_key: str, ring_kind: int, periodic_cell: bool, team: int, chunk: int = CHUNK):
    """``steps`` steps of step_kernel's model in one launch by a team of ``team`` CPU workers taking
    ``chunk`` balls at a time (module docstring; tools/team_chunk.py times other chunks); its arguments
    are step_kernel's, ``steps``, the team's ``sync`` words (SYNC_WORDS i32, any values) and ``zero`` (0)."""
    libc = _libc()

    @ti.kernel
    def team_kernel(px: P2, pv: V2, ps: R2, motion: F1, start: I1, count: I1, sv: V2, sl: V2, si: I2, rev: I2,
                    fg: P2, fv: V3, fa: I2, near: I1, rv: P2, bv: V2, bi: I2, block: P2, image: I1, cell: F1,
                    pebble_offset: P1, ring_mass: R1, grip_offset: P1, grip_cap: I1,
                    ball_count: ti.i32, facet_count: ti.i32, ring_count: ti.i32, pebbles_per_ring: ti.i32,
                    grip_start: ti.i32, grip_count: ti.i32, ring_height: ti.f64, ring_radius: ti.f64, alpha: ti.f64,
                    dt: ti.f64,
                    facet_velocity: P1, ring_drive: P1, grip_shift: P1, params: R2, control: F1,
                    steps: ti.i32, sync: I1, zero: ti.i32):
        """``steps`` time steps of the whole model (step_kernel's), by the team."""
        for word in ti.static((ARRIVED, PASSED, NEXT_CONTACT, NEXT_GATHER)):
            sync[word] = 0  # a serial task before the team's loop
        for u in range(team * TEAM_SPAN):
            if u % TEAM_SPAN == 0:
                worker = u // TEAM_SPAN
                passed = 0
                chunks = (ball_count + chunk - 1) // chunk
                gather_chunks = chunks
                if ti.static(ring_kind == boundaries.SmoothRings.kind):
                    gather_chunks += (boundaries.SmoothRings.pairs(ball_count, ring_count) + chunk - 1) // chunk
                for _ in range(steps):
                    c = ti.atomic_add(sync[NEXT_CONTACT], 1)
                    while c < chunks:
                        for i in range(c * chunk, ti.min(ball_count, (c + 1) * chunk)):
                            ball_loads(law_key, ring_kind, periodic_cell, px, pv, ps, start, count, sv, sl, si, fg,
                                       fv, fa, near, rv, bv, bi, image, cell, ring_mass, ball_count, facet_count,
                                       ring_count, grip_start, ring_height, ring_radius, dt, facet_velocity, params,
                                       control, i)
                        c = ti.atomic_add(sync[NEXT_CONTACT], 1)
                    barrier(sync, team, passed, libc, zero)
                    passed += 1
                    max_displacement_sq = ti.f64(0.0)
                    max_speed_sq = ti.f64(0.0)
                    c = ti.atomic_add(sync[NEXT_GATHER], 1)
                    while c < gather_chunks:
                        if c < chunks:
                            for j in range(c * chunk, ti.min(ball_count, (c + 1) * chunk)):
                                displacement_sq, speed_sq = integrate.gather_ball(periodic_cell, px, pv, ps, sl, rev,
                                                                                  control, alpha, dt, j)
                                max_displacement_sq = ti.max(max_displacement_sq, displacement_sq)
                                max_speed_sq = ti.max(max_speed_sq, speed_sq)
                        else:
                            if ti.static(ring_kind == boundaries.SmoothRings.kind):
                                pairs = boundaries.SmoothRings.pairs(ball_count, ring_count)
                                for pair in range((c - chunks) * chunk, ti.min(pairs, (c - chunks + 1) * chunk)):
                                    boundaries.SmoothRings.block_sum(bv, bi, block, ball_count, ring_count, pair)
                        c = ti.atomic_add(sync[NEXT_GATHER], 1)
                    # A max is exact: the same bits whichever worker saw which ball.
                    ti.atomic_max(motion[0], ti.sqrt(max_displacement_sq))
                    ti.atomic_max(motion[1], ti.sqrt(max_speed_sq))
                    barrier(sync, team, passed, libc, zero)
                    passed += 1
                    if worker == 0:
                        move_boundaries(ring_kind, periodic_cell, True, px, pv, sl, rev, fg, rv, bv, bi, block, cell,
                                        motion, pebble_offset, ring_mass, grip_offset, grip_cap, ball_count,
                                        facet_count, ring_count, pebbles_per_ring, grip_start, grip_count, alpha, dt,
                                        facet_velocity, ring_drive, grip_shift, control)
                        sync[NEXT_CONTACT] = 0  # every worker has taken its last chunk of both phases
                        sync[NEXT_GATHER] = 0
                    barrier(sync, team, passed, libc, zero)
                    passed += 1

    return team_kernel


def team_size() -> int:
    """The team's size: Taichi's CPU worker threads (never more: each worker needs a thread)."""
    return int(ti.lang.impl.current_cfg().cpu_max_num_threads)


@ti.kernel
def _probe(sync: I1, team: ti.i32, zero: ti.i32, spins: ti.i32):
    """Each of ``team`` workers arrives, then waits at most ``spins`` reads for all; sync[1] counts the
    workers that saw all arrive."""
    sync[0] = 0
    sync[1] = 0
    for u in range(team * TEAM_SPAN):
        if u % TEAM_SPAN == 0:
            ti.atomic_add(sync[0], 1)
            n = 0
            while ti.atomic_add(sync[0], zero) < team and n < spins:
                n += 1
            if ti.atomic_add(sync[0], zero) >= team:
                ti.atomic_add(sync[1], 1)


@functools.cache
def team_ready() -> bool:
    """True when a team's workers run at once here (the CPU of x86-64 Linux, and a probe of Taichi's
    pool in which every worker sees all the others arrive); a team kernel is not used otherwise."""
    if runtime.active_arch() != "cpu" or not sys.platform.startswith("linux") or platform.machine() != "x86_64":
        return False
    team = team_size()
    sync = ti.ndarray(ti.i32, shape=2)
    for _ in range(3):  # a worker may be slow to wake the first time
        _probe(sync, team, 0, 50_000_000)
        if int(sync[1]) == team:
            return True
    return False
