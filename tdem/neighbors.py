"""Cell-grid neighbour search building a Verlet half list with contact history.

Each ball i owns a row of slots holding partners q > i (balls or pebbles)
within r_i + r_q + skin, with the pair's history (shear force, rolling moment,
active flag) in the same slot. A rebuild first copies each row's partners and
history into a HistoryStash (half a slot set: no loads), then rewrites the
rows in place and carries each pair's history across by pair key, so history
survives rebuilds. The reverse
list (for each particle, the slots where it is the partner) lets forces be
gathered per particle without float atomics, so runs are bitwise repeatable
.

Everything runs in parallel and still gives the same lists on every run:
particles are counted into cells with integer atomics, the cell offsets come
from a blocked prefix sum, and each cell's (and each reverse row's) entries
are sorted by index after the scatter, so the order never depends on thread
scheduling. Buffers that overflow (slots per ball, reverse entries, cells)
report the size they needed and the host grows them (JAX-MD's partition.py
pattern): `NeighborSearch.rebuild` answers every overflow before it returns.
"""


import math

import numpy as np
import taichi as ti

from .launch import read
from .storage import RADIUS, F1, F2, I1, I2, I3, V2, V3, X, View, scalars, vectors

vec3 = ti.math.vec3
ivec3 = ti.math.ivec3

MAX_CELLS_PER_AXIS = 256
SCAN_BLOCK = 512  # cells per block of the prefix sum

# Last index of ContactSlots.sv (vec3) and ContactSlots.si (i32).
SHEAR, ROLL, FORCE, TORQUE = range(4)
PARTNER, ACTIVE = range(2)


class ContactSlots:
    """Per-ball slot arrays of one neighbour list, packed.

    count: (B,) i32 partners in each row.
    sv: (B, S, 4) vec3 f64: [SHEAR] linear shear force [N], [ROLL] rolling moment
    [N m], [FORCE] contact force on the partner [N], [TORQUE] moment on the
    partner about its centre [N m]. si: (B, S, 2) i32: [PARTNER] particle index,
    [ACTIVE] 1 while in contact. The attributes named after each quantity are
    host views (shear, roll, force, torque, partner, active).
    """

    NAMES = ("count", "partner", "shear", "roll", "active", "force", "torque")

    def __init__(self, ball_count: int, slots: int):
        self.ball_count = ball_count
        self.slots = slots
        self.count = scalars(ti.i32, ball_count)
        self.sv = vectors(ball_count, slots, 4)
        self.si = scalars(ti.i32, ball_count, slots, 2)
        self.shear, self.roll, self.force, self.torque = (View(self.sv, k) for k in range(4))
        self.partner, self.active = View(self.si, PARTNER), View(self.si, ACTIVE)

    def live(self) -> np.ndarray:
        """(B, S) bool: listed (k < count) and in contact. Entries past a row's count are zero
        (build_rows clears them)."""
        listed = self.count.to_numpy()[: self.ball_count, None] > np.arange(self.slots)
        return listed & (self.active.to_numpy()[: self.ball_count] == 1)


class HistoryStash:
    """What a rebuild carries from the list it replaces: count (B,), hv (B, S, 2) vec3 [SHEAR, ROLL],
    hi (B, S, 2) i32 [PARTNER, ACTIVE] (the same last indices as ContactSlots, without the loads)."""

    def __init__(self, ball_count: int, slots: int):
        self.slots = slots
        self.count = scalars(ti.i32, ball_count)
        self.hv = vectors(ball_count, slots, 2)
        self.hi = scalars(ti.i32, ball_count, slots, 2)

    def arrays(self) -> list:
        return [self.count, self.hv, self.hi]


@ti.kernel
def stash_history(count: I1, sv: V3, si: I3, ball_count: ti.i32, stash_count: I1, hv: V3, hi: I3):
    """Copy each row's listed partners, history and active flags into the stash."""
    for i in range(ball_count):
        stash_count[i] = count[i]
        for k in range(count[i]):
            hv[i, k, SHEAR] = sv[i, k, SHEAR]
            hv[i, k, ROLL] = sv[i, k, ROLL]
            hi[i, k, PARTNER] = si[i, k, PARTNER]
            hi[i, k, ACTIVE] = si[i, k, ACTIVE]


class ReverseList:
    """For each particle q, rev[q, 0] = how many slots name it as partner, rev[q, 1:] their flat
    indices (i * S + k), ascending. count and slot are host views."""

    def __init__(self, particle_count: int, capacity: int):
        self.capacity = capacity
        self.rev = scalars(ti.i32, particle_count, capacity + 1)
        self.count = View(self.rev, cols=0)
        self.slot = View(self.rev, cols=slice(1, None))


class CellGrid:
    """Particles sorted by cell: cell_start (C+1,), cell_particles (P,), cell_of (P,)."""

    def __init__(self, particle_count: int, cell_count: int):
        self.cell_count = cell_count
        self.cell_of = scalars(ti.i32, particle_count)
        self.cell_start = scalars(ti.i32, cell_count + 1)
        self.cell_fill = scalars(ti.i32, cell_count)
        self.block_offset = scalars(ti.i32, (cell_count + SCAN_BLOCK - 1) // SCAN_BLOCK + 1)
        self.cell_particles = scalars(ti.i32, particle_count)


@ti.kernel
def bounding_box(pv: V2, particle_count: ti.i32, box: F1):
    """box = (xmin, ymin, zmin, xmax, ymax, zmax) [m] of the particle centres (pv[X, :])."""
    for c in ti.static(range(3)):
        box[c] = 1e300
        box[3 + c] = -1e300
    for i in range(particle_count):
        for c in ti.static(range(3)):
            ti.atomic_min(box[c], pv[X, i][c])
            ti.atomic_max(box[3 + c], pv[X, i][c])


@ti.func
def cell_coords(x: vec3, origin: vec3, cell_size: ti.f64, dims: ivec3) -> ivec3:
    cell = ti.cast(ti.floor((x - origin) / cell_size), ti.i32)
    return ti.math.clamp(cell, 0, dims - 1)


@ti.kernel
def bin_particles(pv: V2, particle_count: ti.i32, cell_count: ti.i32, origin: vec3, cell_size: ti.f64,
                  dims: ivec3, cell_of: I1, cell_start: I1, cell_fill: I1, block_offset: I1, cell_particles: I1):
    """Counting sort of particles by cell; ascending particle index within a cell."""
    for c in range(cell_count):
        cell_fill[c] = 0
    for i in range(particle_count):
        cell = cell_coords(pv[X, i], origin, cell_size, dims)
        flat = (cell[2] * dims[1] + cell[1]) * dims[0] + cell[0]
        cell_of[i] = flat
        ti.atomic_add(cell_fill[flat], 1)
    # Blocked exclusive prefix sum of the counts: within blocks in parallel,
    # then over the block totals, then the block offsets added back.
    blocks = (cell_count + SCAN_BLOCK - 1) // SCAN_BLOCK
    for b in range(blocks):
        running = 0
        for c in range(b * SCAN_BLOCK, ti.min(cell_count, (b + 1) * SCAN_BLOCK)):
            cell_start[c] = running
            running += cell_fill[c]
        block_offset[b + 1] = running
    ti.loop_config(serialize=True)
    for b in range(blocks):
        block_offset[b + 1] += block_offset[b]
    for c in range(cell_count):
        cell_start[c] += block_offset[c // SCAN_BLOCK]
        cell_fill[c] = 0
    cell_start[cell_count] = block_offset[blocks]
    for i in range(particle_count):
        cell = cell_of[i]
        cell_particles[cell_start[cell] + ti.atomic_add(cell_fill[cell], 1)] = i
    for c in range(cell_count):  # insertion sort of each (short) cell
        start, end = cell_start[c], cell_start[c + 1]
        for k in range(start + 1, end):
            value = cell_particles[k]
            m = k - 1
            while m >= start and cell_particles[m] > value:
                cell_particles[m + 1] = cell_particles[m]
                m -= 1
            cell_particles[m + 1] = value


@ti.kernel
def build_rows(pv: V2, ps: F2, ball_count: ti.i32, skin: ti.f64,
               origin: vec3, cell_size: ti.f64, dims: ivec3, cell_start: I1, cell_particles: I1,
               old_count: I1, old_sv: V3, old_si: I3, new_count: I1, new_sv: V3, new_si: I3, needed: I1):
    """Fill each ball's row with partners q > i within r_i + r_q + skin.

    History is copied from the old row (a HistoryStash: old_sv holds [SHEAR, ROLL])
    when the pair was already listed; the slot load starts at zero (the contact
    kernel fills active slots) and slots past the new count are cleared.
    needed[0] receives the largest row length asked for (overflow check).
    """
    slots = new_si.shape[1]
    most = 0
    for i in range(ball_count):
        xi = pv[X, i]
        ri = ps[RADIUS, i]
        home = cell_coords(xi, origin, cell_size, dims)
        n = 0
        for dz, dy, dx in ti.static(ti.ndrange((-1, 2), (-1, 2), (-1, 2))):
            cell = home + ivec3(dx, dy, dz)
            if (cell >= 0).all() and (cell < dims).all():
                flat = (cell[2] * dims[1] + cell[1]) * dims[0] + cell[0]
                for s in range(cell_start[flat], cell_start[flat + 1]):
                    q = cell_particles[s]
                    cutoff = ri + ps[RADIUS, q] + skin
                    if q > i and (pv[X, q] - xi).norm_sqr() < cutoff * cutoff:
                        if n < slots:
                            new_si[i, n, PARTNER] = q
                            for v in ti.static(range(4)):
                                new_sv[i, n, v] = vec3(0.0)
                            new_si[i, n, ACTIVE] = 0
                            for k in range(old_count[i]):
                                if old_si[i, k, PARTNER] == q:
                                    new_sv[i, n, SHEAR] = old_sv[i, k, SHEAR]
                                    new_sv[i, n, ROLL] = old_sv[i, k, ROLL]
                                    new_si[i, n, ACTIVE] = old_si[i, k, ACTIVE]
                        n += 1
        new_count[i] = ti.min(n, slots)
        for k in range(ti.min(n, slots), slots):
            for v in ti.static(range(4)):
                new_sv[i, k, v] = vec3(0.0)
            new_si[i, k, PARTNER] = 0
            new_si[i, k, ACTIVE] = 0
        ti.atomic_max(most, n)
    needed[0] = most


@ti.kernel
def build_reverse(count: I1, si: I3, ball_count: ti.i32, particle_count: ti.i32, rev: I2, needed: I1):
    """For each particle, list the slots (i * S + k) naming it as partner, in ascending slot order."""
    width = si.shape[1]
    capacity = rev.shape[1] - 1
    for q in range(particle_count):
        rev[q, 0] = 0
    # One thread per slot, not a loop over each row's count: Mesa's CPU Vulkan
    # driver loses atomic increments made inside loops whose trip count differs
    # between threads (the order is restored by the sort below either way).
    for flat in range(ball_count * width):
        i = flat // width
        k = flat % width
        if k < count[i]:
            q = si[i, k, PARTNER]
            m = ti.atomic_add(rev[q, 0], 1)
            if m < capacity:
                rev[q, 1 + m] = flat
    most = 0
    for q in range(particle_count):
        ti.atomic_max(most, rev[q, 0])
        n = ti.min(rev[q, 0], capacity)
        rev[q, 0] = n
        for k in range(2, n + 1):  # insertion sort of the (short) row
            value = rev[q, k]
            m = k - 1
            while m >= 1 and rev[q, m] > value:
                rev[q, m + 1] = rev[q, m]
                m -= 1
            rev[q, m + 1] = value
    needed[0] = most


class NeighborSearch:
    """Owns the grid and rebuilds a ContactSlots set from particle positions."""

    def __init__(self, particle_count: int, max_radius: float, skin: float):
        self.particle_count = particle_count
        self.skin = skin
        self.min_cell = 2.0 * max_radius + skin  # one cell covers the largest cutoff
        self._box = scalars(ti.f64, 6)
        self._needed = scalars(ti.i32, 1)
        self.grid: CellGrid | None = None
        self.stash: HistoryStash | None = None  # the list a rebuild replaces, its history only
        self.rebuild_count = 0

    def _layout(self, pv) -> tuple[np.ndarray, float, np.ndarray]:
        bounding_box(pv, self.particle_count, self._box)
        box = self._box.to_numpy()
        if not np.all(np.isfinite(box)):
            raise FloatingPointError("particle positions are not finite")
        extent = np.maximum(box[3:] - box[:3], 0.0)
        cell_size = max(self.min_cell, float(extent.max()) / (MAX_CELLS_PER_AXIS - 1))
        dims = np.maximum(np.floor(extent / cell_size).astype(np.int64) + 1, 1)
        return box[:3], cell_size, dims

    def rebuild(self, pv, ps, ball_count: int, slots: ContactSlots,
                reverse: ReverseList) -> tuple[ContactSlots, ReverseList]:
        """Rebuild ``slots`` in place (history carried over) and its reverse list; return them, or
        larger ones where they overflowed.

        pv, ps: the State's packed particle vectors and scalars (positions pv[X, :], radii ps[RADIUS, :]).
        """
        origin, cell_size, dims = self._layout(pv)
        cell_count = int(np.prod(dims))
        if self.grid is None or self.grid.cell_count < cell_count:
            self.grid = CellGrid(self.particle_count, max(cell_count, 2 * (self.grid.cell_count if self.grid else 0)))
        grid = self.grid
        o = ti.math.vec3(*origin)
        d = ti.math.ivec3(*dims.tolist())
        bin_particles(pv, self.particle_count, cell_count, o, cell_size, d, grid.cell_of, grid.cell_start,
                      grid.cell_fill, grid.block_offset, grid.cell_particles)
        if self.stash is None or self.stash.slots != slots.slots:
            self.stash = HistoryStash(ball_count, slots.slots)
        stash = self.stash
        stash_history(slots.count, slots.sv, slots.si, ball_count, stash.count, stash.hv, stash.hi)
        while True:
            build_rows(pv, ps, ball_count, self.skin, o, cell_size, d, grid.cell_start, grid.cell_particles,
                       stash.count, stash.hv, stash.hi, slots.count, slots.sv, slots.si, self._needed)
            needed = int(read(self._needed, 0))
            if needed <= slots.slots:
                break
            slots = ContactSlots(ball_count, _grown(needed))  # the stash still holds the old list
        self.rebuild_count += 1
        return slots, self.reverse_for(slots, reverse)

    def reverse_for(self, slots: ContactSlots, reverse: ReverseList) -> ReverseList:
        """Rebuild only the reverse list (after restoring slots from a checkpoint)."""
        capacity = reverse.capacity
        while True:
            rev = reverse if capacity == reverse.capacity else ReverseList(self.particle_count, capacity)
            build_reverse(slots.count, slots.si, slots.ball_count, self.particle_count, rev.rev, self._needed)
            needed = int(read(self._needed, 0))
            if needed <= capacity:
                return rev
            capacity = _grown(needed)


def _grown(needed: int) -> int:
    """Capacity after an overflow: a quarter more than asked, at least 4 more."""
    return max(needed + 4, int(math.ceil(needed * 1.25)))
