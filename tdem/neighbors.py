"""Cell-grid neighbour search building a Verlet half list with contact history.

Each ball i owns a row of slots holding partners q > i (balls or pebbles)
within r_i + r_q + skin, with the pair's history (shear force, rolling moment,
active flag) in the same slot. A rebuild writes a new row set and carries each
pair's history across by pair key, so history survives rebuilds. The reverse
list (for each particle, the slots where it is the partner) lets forces be
gathered per particle without float atomics, so runs are bitwise repeatable
(design.md principle 4).

Cell binning and the reverse list are filled serially: the fill order decides
the slot order, and a serial pass is the cheap way to make it deterministic.
"""


import math

import numpy as np
import taichi as ti

vec3 = ti.math.vec3
ivec3 = ti.math.ivec3
V1 = ti.types.ndarray(dtype=vec3, ndim=1)
V2 = ti.types.ndarray(dtype=vec3, ndim=2)
F1 = ti.types.ndarray(dtype=ti.f64, ndim=1)
I1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
I2 = ti.types.ndarray(dtype=ti.i32, ndim=2)

MAX_CELLS_PER_AXIS = 256


class ContactSlots:
    """Per-ball slot arrays of one neighbour list.

    count: (B,) i32 partners in each row; partner: (B, S) i32 particle index;
    shear: (B, S) vec3 f64 linear shear force [N]; roll: (B, S) vec3 f64
    rolling moment [N m]; active: (B, S) i32 1 while in contact;
    force: (B, S) vec3 f64 contact force on the partner [N];
    torque: (B, S) vec3 f64 moment on the partner about its centre [N m].
    """

    NAMES = ("count", "partner", "shear", "roll", "active", "force", "torque")

    def __init__(self, ball_count: int, slots: int):
        rows = max(ball_count, 1)
        self.ball_count = ball_count
        self.slots = slots
        self.count = ti.ndarray(ti.i32, shape=rows)
        self.partner = ti.ndarray(ti.i32, shape=(rows, slots))
        self.shear = ti.Vector.ndarray(3, ti.f64, shape=(rows, slots))
        self.roll = ti.Vector.ndarray(3, ti.f64, shape=(rows, slots))
        self.active = ti.ndarray(ti.i32, shape=(rows, slots))
        self.force = ti.Vector.ndarray(3, ti.f64, shape=(rows, slots))
        self.torque = ti.Vector.ndarray(3, ti.f64, shape=(rows, slots))
        for name in ("count", "partner", "active"):
            getattr(self, name).fill(0)
        for name in ("shear", "roll", "force", "torque"):
            getattr(self, name).fill(0.0)


class ReverseList:
    """For each particle, the flat slot indices (i * S + k) where it is partner.

    count: (P,) i32; slot: (P, R) i32.
    """

    def __init__(self, particle_count: int, capacity: int):
        self.capacity = capacity
        self.count = ti.ndarray(ti.i32, shape=max(particle_count, 1))
        self.slot = ti.ndarray(ti.i32, shape=(max(particle_count, 1), capacity))
        self.count.fill(0)
        self.slot.fill(0)


class CellGrid:
    """Particles sorted by cell: cell_start (C+1,), cell_particles (P,), cell_of (P,)."""

    def __init__(self, particle_count: int, cell_count: int):
        self.cell_count = cell_count
        self.cell_of = ti.ndarray(ti.i32, shape=max(particle_count, 1))
        self.cell_start = ti.ndarray(ti.i32, shape=cell_count + 1)
        self.cursor = ti.ndarray(ti.i32, shape=cell_count)
        self.cell_particles = ti.ndarray(ti.i32, shape=max(particle_count, 1))


@ti.kernel
def bounding_box(position: V1, particle_count: ti.i32, box: F1):
    """box = (xmin, ymin, zmin, xmax, ymax, zmax) [m] of the particle centres."""
    for c in ti.static(range(3)):
        box[c] = 1e300
        box[3 + c] = -1e300
    for i in range(particle_count):
        for c in ti.static(range(3)):
            ti.atomic_min(box[c], position[i][c])
            ti.atomic_max(box[3 + c], position[i][c])


@ti.func
def cell_coords(x: vec3, origin: vec3, cell_size: ti.f64, dims: ivec3) -> ivec3:
    cell = ti.cast(ti.floor((x - origin) / cell_size), ti.i32)
    return ti.math.clamp(cell, 0, dims - 1)


@ti.kernel
def bin_particles(position: V1, particle_count: ti.i32, origin: vec3, cell_size: ti.f64, dims: ivec3,
                  cell_of: I1, cell_start: I1, cursor: I1, cell_particles: I1):
    """Counting sort of particles by cell; ascending particle index within a cell."""
    for c in range(cell_start.shape[0]):
        cell_start[c] = 0
    for i in range(particle_count):
        cell = cell_coords(position[i], origin, cell_size, dims)
        cell_of[i] = (cell[2] * dims[1] + cell[1]) * dims[0] + cell[0]
    ti.loop_config(serialize=True)
    for i in range(particle_count):
        cell_start[cell_of[i] + 1] += 1
    ti.loop_config(serialize=True)
    for c in range(cursor.shape[0]):
        cell_start[c + 1] += cell_start[c]
    for c in range(cursor.shape[0]):
        cursor[c] = cell_start[c]
    ti.loop_config(serialize=True)
    for i in range(particle_count):
        cell = cell_of[i]
        cell_particles[cursor[cell]] = i
        cursor[cell] += 1


@ti.kernel
def build_rows(position: V1, radius: F1, ball_count: ti.i32, skin: ti.f64,
               origin: vec3, cell_size: ti.f64, dims: ivec3, cell_start: I1, cell_particles: I1,
               old_count: I1, old_partner: I2, old_shear: V2, old_roll: V2, old_active: I2,
               new_count: I1, new_partner: I2, new_shear: V2, new_roll: V2, new_active: I2,
               new_force: V2, new_torque: V2, needed: I1):
    """Fill each ball's row with partners q > i within r_i + r_q + skin.

    History is copied from the old row when the pair was already listed; the
    slot load starts at zero (the contact kernel fills active slots).
    needed[0] receives the largest row length asked for (overflow check).
    """
    slots = new_partner.shape[1]
    for i in range(ball_count):
        xi = position[i]
        ri = radius[i]
        home = cell_coords(xi, origin, cell_size, dims)
        n = 0
        for dz, dy, dx in ti.static(ti.ndrange((-1, 2), (-1, 2), (-1, 2))):
            cell = home + ivec3(dx, dy, dz)
            if (cell >= 0).all() and (cell < dims).all():
                flat = (cell[2] * dims[1] + cell[1]) * dims[0] + cell[0]
                for s in range(cell_start[flat], cell_start[flat + 1]):
                    q = cell_particles[s]
                    cutoff = ri + radius[q] + skin
                    if q > i and (position[q] - xi).norm_sqr() < cutoff * cutoff:
                        if n < slots:
                            new_partner[i, n] = q
                            new_shear[i, n] = vec3(0.0)
                            new_roll[i, n] = vec3(0.0)
                            new_active[i, n] = 0
                            new_force[i, n] = vec3(0.0)
                            new_torque[i, n] = vec3(0.0)
                            for k in range(old_count[i]):
                                if old_partner[i, k] == q:
                                    new_shear[i, n] = old_shear[i, k]
                                    new_roll[i, n] = old_roll[i, k]
                                    new_active[i, n] = old_active[i, k]
                        n += 1
        new_count[i] = ti.min(n, slots)
        ti.atomic_max(needed[0], n)


@ti.kernel
def build_reverse(count: I1, partner: I2, ball_count: ti.i32, particle_count: ti.i32,
                  reverse_count: I1, reverse_slot: I2, needed: I1):
    """For each particle, list the slots (i * S + k) naming it as partner, in slot order."""
    slots = partner.shape[1]
    capacity = reverse_slot.shape[1]
    for q in range(particle_count):
        reverse_count[q] = 0
    ti.loop_config(serialize=True)
    for i in range(ball_count):
        for k in range(count[i]):
            q = partner[i, k]
            m = reverse_count[q]
            if m < capacity:
                reverse_slot[q, m] = i * slots + k
            reverse_count[q] = m + 1
    for q in range(particle_count):
        ti.atomic_max(needed[0], reverse_count[q])
        reverse_count[q] = ti.min(reverse_count[q], capacity)


class NeighborSearch:
    """Owns the grid and rebuilds a ContactSlots set from particle positions."""

    def __init__(self, particle_count: int, max_radius: float, skin: float):
        self.particle_count = particle_count
        self.skin = skin
        self.min_cell = 2.0 * max_radius + skin  # one cell covers the largest cutoff
        self._box = ti.ndarray(ti.f64, shape=6)
        self._needed = ti.ndarray(ti.i32, shape=1)
        self.grid: CellGrid | None = None
        self._spare: ContactSlots | None = None  # the previous slot set, reused as the next target
        self.rebuild_count = 0

    def _layout(self, position: ti.Ndarray) -> tuple[np.ndarray, float, np.ndarray]:
        bounding_box(position, self.particle_count, self._box)
        box = self._box.to_numpy()
        if not np.all(np.isfinite(box)):
            raise FloatingPointError("particle positions are not finite")
        extent = np.maximum(box[3:] - box[:3], 0.0)
        cell_size = max(self.min_cell, float(extent.max()) / (MAX_CELLS_PER_AXIS - 1))
        dims = np.maximum(np.floor(extent / cell_size).astype(np.int64) + 1, 1)
        return box[:3], cell_size, dims

    def rebuild(self, position: ti.Ndarray, radius: ti.Ndarray, ball_count: int,
                old: ContactSlots, reverse: ReverseList) -> tuple[ContactSlots, ReverseList]:
        """Return a new slot set (history carried over) and its reverse list, growing as needed."""
        origin, cell_size, dims = self._layout(position)
        cell_count = int(np.prod(dims))
        if self.grid is None or self.grid.cell_count < cell_count:
            self.grid = CellGrid(self.particle_count, max(cell_count, 2 * (self.grid.cell_count if self.grid else 0)))
        grid = self.grid
        # Unused trailing cells stay empty: dims fix how many are addressed.
        o = ti.math.vec3(*origin)
        d = ti.math.ivec3(*dims.tolist())
        bin_particles(position, self.particle_count, o, cell_size, d, grid.cell_of, grid.cell_start,
                      grid.cursor, grid.cell_particles)
        slots = old.slots
        while True:
            new = self._spare if self._spare is not None and self._spare.slots == slots \
                else ContactSlots(ball_count, slots)
            self._needed.fill(0)
            build_rows(position, radius, ball_count, self.skin, o, cell_size, d, grid.cell_start,
                       grid.cell_particles, old.count, old.partner, old.shear, old.roll, old.active,
                       new.count, new.partner, new.shear, new.roll, new.active, new.force, new.torque,
                       self._needed)
            needed = int(self._needed.to_numpy()[0])
            if needed <= slots:
                break
            slots = _grown(needed)
        self._spare = old if old.slots == slots else None
        self.rebuild_count += 1
        return new, self.reverse_for(new, reverse)

    def reverse_for(self, slots: ContactSlots, reverse: ReverseList) -> ReverseList:
        """Rebuild only the reverse list (after restoring slots from a checkpoint)."""
        capacity = reverse.capacity
        while True:
            rev = reverse if capacity == reverse.capacity else ReverseList(self.particle_count, capacity)
            self._needed.fill(0)
            build_reverse(slots.count, slots.partner, slots.ball_count, self.particle_count, rev.count,
                          rev.slot, self._needed)
            needed = int(self._needed.to_numpy()[0])
            if needed <= capacity:
                return rev
            capacity = _grown(needed)


def _grown(needed: int) -> int:
    """Capacity after an overflow: a quarter more than asked, at least 4 more."""
    return max(needed + 4, int(math.ceil(needed * 1.25)))
