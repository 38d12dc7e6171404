"""Cell-grid neighbour search building a Verlet half list with contact history.

The list is compressed sparse rows (CSR): ball i owns the slots
start[i] .. start[i] + count[i] - 1 of flat slot arrays, one per partner q > i
(a ball, a ring pebble or a cap grip) within r_i + r_q + skin, with the pair's
history (shear force, rolling moment, active flag) in the same slot. Rows take
only the room they need, so memory follows the mean row length rather than the
longest row. A rebuild first copies the listed slots into a HistoryStash (no
loads), counts each row (searching the 3 x 3 x 3 cells around each ball as
nine runs of three cells consecutive in memory, and keeping the first
FOUND_PER_BALL candidates), places the rows with a prefix sum, then writes them
(from the kept candidates, or from a second search for a longer row) and
carries each pair's history across by pair key, so history survives
rebuilds. The reverse list (for each particle, the slots where it is the
partner) lets forces be gathered per particle without float atomics, so runs
are bitwise repeatable.

Everything runs in parallel and still gives the same lists on every run:
particles are counted into cells with integer atomics, the cell and row
offsets come from a blocked prefix sum, and each cell's (and each reverse
row's) entries are sorted by index after the scatter, so the order never
depends on thread scheduling. Buffers that overflow (slot capacity, reverse
entries, cells) report the size they needed and the host grows them (JAX-MD's
partition.py pattern): `NeighborSearch.rebuild` answers every overflow before
it returns.
"""


import math

import numpy as np
import taichi as ti

from tdem.solver.launch import read
from tdem.solver.storage import RADIUS, F1, I1, I2, P2, R2, V2, X, View, pos3, scalars, vectors

vec3 = ti.math.vec3
ivec3 = ti.math.ivec3

MAX_CELLS_PER_AXIS = 256
SCAN_BLOCK = 512  # entries per block of the prefix sums
INITIAL_SLOTS_PER_BALL = 6  # list capacity per ball before the first overflow (dense packings list 3-4)
INITIAL_REVERSE_CAPACITY = 12  # slots naming one particle, before the first overflow
# The counting pass lists a pair when it is within (1 + COUNT_MARGIN) times its cutoff, the
# writing pass within the cutoff: a row's room is never less than what the writing pass finds,
# however the compiler contracts the two passes' arithmetic (fast math may use FMA in one
# and not the other).
COUNT_MARGIN = 1.0e-9
# The counting pass keeps each ball's first candidates (those within the counting cutoff) so
# that the writing pass need not search the cells again; a ball with more searches again.
FOUND_PER_BALL = 8

# Last index of ContactSlots.sv (vec3, by slot), ContactSlots.sl (vec3, by load entry) and ContactSlots.si (i32).
SHEAR, ROLL = range(2)
FORCE, TORQUE = range(2)
PARTNER, ACTIVE, OWNER, ENTRY, SOURCE = range(5)


class ContactSlots:
    """One neighbour list in CSR form, packed.

    start: (B + 1,) i32, ball i's row begins at slot start[i]; count: (B,) i32 partners listed in
    it (slots start[i] + count[i] .. start[i + 1] - 1 are unused and cleared); sv: (C, 2) vec3
    of the real type, each slot's history: [SHEAR] linear shear force [N], [ROLL] rolling moment
    [N m]; sl: (C, 2) vec3 of the real type, each load entry's [FORCE] contact force on the
    partner [N] and [TORQUE] moment on the partner about its centre [N m]; si: (C, 5) i32:
    [PARTNER] particle index, [ACTIVE] 1 while in contact, [OWNER] the row's ball, [ENTRY] the
    slot's load entry, [SOURCE] the slot whose loads entry e holds. C is the capacity.

    A slot's loads are kept at its entry, not at the slot: the entries are the listed slots
    ordered by partner, then by slot (build_reverse numbers them), so the gather reads each
    particle's loads from consecutive entries. Read by slot, they lay scattered over the rows
    of the particle's lower-index partners, and at 200,000 balls the gather cost 5x a ball what
    it cost at 14,000 (docs, performance).

    The attributes named after each quantity are host views by slot (shear, roll, force, torque,
    partner, active, owner). In a periodic cell, image (C,) i32 is each pair's image code
    (tdem.solver.periodic); elsewhere it is one unused entry.
    """

    # What a checkpoint holds: the owners follow from start. The loads too: a stage that starts
    # from a checkpoint reads them before its first step (a periodic cell's stress, the cap grips'
    # load: the servo's first update).
    NAMES = ("start", "count", "partner", "shear", "roll", "active", "force", "torque")
    LOADS = ("force", "torque")  # absent from checkpoints written before they were kept: zero

    def __init__(self, ball_count: int, capacity: int, *, periodic: bool = False):
        self.ball_count = ball_count
        self.capacity = max(int(capacity), 1)
        self.periodic = periodic
        self.image = scalars(ti.i32, self.capacity if periodic else 1)
        self.start = scalars(ti.i32, ball_count + 1)
        self.count = scalars(ti.i32, ball_count)
        self.sv = vectors(self.capacity, 2)
        self.sl = vectors(self.capacity, 2)
        self.si = scalars(ti.i32, self.capacity, 5)
        self.shear, self.roll = View(self.sv, SHEAR), View(self.sv, ROLL)
        self.force, self.torque = LoadView(self, FORCE), LoadView(self, TORQUE)
        self.partner, self.active, self.owner = (View(self.si, k) for k in (PARTNER, ACTIVE, OWNER))

    def used(self) -> int:
        """Slots up to the end of the last row."""
        return int(read(self.start, self.ball_count))

    def live(self) -> np.ndarray:
        """(used,) bool: slots in contact (unused slots are cleared, so never active)."""
        return self.active.to_numpy()[: self.used()] == 1

    def live_pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ball, partner, slot) of each slot in contact, in slot order, by device index
        (State.live_pairs gives the balls' ids)."""
        index = np.flatnonzero(self.live())
        si = self.si.to_numpy()
        return si[index, OWNER], si[index, PARTNER], index

    def entries(self) -> tuple[np.ndarray, np.ndarray]:
        """(slot, entry) of every listed slot, on the host from the rows and partners (the order
        build_reverse gives: by partner, then by slot), so that it holds before the reverse list
        is rebuilt."""
        start = self.start.to_numpy()[: self.ball_count].astype(np.int64)
        count = self.rows().astype(np.int64)
        slot = np.repeat(start, count) + np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
        order = np.argsort(self.partner.to_numpy()[slot], kind="stable")
        entry = np.empty_like(order)
        entry[order] = np.arange(len(order))
        return slot, entry

    def rows(self) -> np.ndarray:
        """(B,) partners listed in each row (a host copy of count)."""
        return self.count.to_numpy()[: self.ball_count]

    def names(self) -> tuple[str, ...]:
        """What a checkpoint holds of this list (NAMES, and the image codes in a periodic cell)."""
        return self.NAMES + (("image",) if self.periodic else ())

    def load_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Fill from a checkpoint's ``slots_<name>`` arrays (names())."""
        for name in self.names():
            if name in self.LOADS and f"slots_{name}" not in arrays:
                continue
            getattr(self, name).from_numpy(arrays[f"slots_{name}"])
        start = arrays["slots_start"]
        owner = np.zeros(self.capacity, np.int32)
        owner[: start[-1]] = np.repeat(np.arange(self.ball_count, dtype=np.int32), np.diff(start))
        self.owner.from_numpy(owner)

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> "ContactSlots":
        """The list a checkpoint holds: CSR, or the per-ball rows (B, S) of checkpoints written
        before the list was CSR (converted: listed slots kept in row order)."""
        if arrays["slots_partner"].ndim == 1:
            slots = cls(len(arrays["slots_count"]), len(arrays["slots_partner"]), periodic="slots_image" in arrays)
            slots.load_arrays(arrays)
            return slots
        count = arrays["slots_count"].astype(np.int32)
        listed = count[:, None] > np.arange(arrays["slots_partner"].shape[1])
        slots = cls(len(count), max(int(count.sum()), 1))
        converted = {"slots_start": np.concatenate([[0], np.cumsum(count)]).astype(np.int32), "slots_count": count}
        for name in ("partner", "shear", "roll", "active"):
            rows = arrays[f"slots_{name}"][listed]
            flat = np.zeros((slots.capacity,) + rows.shape[1:], rows.dtype)
            flat[: len(rows)] = rows
            converted[f"slots_{name}"] = flat
        slots.load_arrays(converted)
        return slots


class LoadView:
    """A slot load (sl's FORCE or TORQUE, kept by load entry) seen by slot on the host, as a View;
    unlisted slots read zero. Read through the device's numbering (si[entry, SOURCE], which
    build_reverse keeps with every list), written (a checkpoint's loads, restored before the
    reverse list is rebuilt) through the host's, ContactSlots.entries()."""

    def __init__(self, slots: ContactSlots, column: int):
        self.slots = slots
        self.entries = View(slots.sl, column)

    def to_numpy(self) -> np.ndarray:
        by_entry = self.entries.to_numpy()
        listed = int(self.slots.rows().sum())
        values = np.zeros_like(by_entry)
        values[self.slots.si.to_numpy()[:listed, SOURCE]] = by_entry[:listed]
        return values

    def from_numpy(self, values: np.ndarray) -> None:
        slot, entry = self.slots.entries()
        by_entry = np.zeros_like(self.entries.to_numpy())
        by_entry[entry] = np.asarray(values)[slot]
        self.entries.from_numpy(by_entry)


class HistoryStash:
    """What a rebuild carries from the list it replaces: start (B + 1,), count (B,), hv (C, 2) vec3
    [SHEAR, ROLL], hi (C, 2) i32 [PARTNER, ACTIVE] (the same last indices as ContactSlots, without
    the loads and owners)."""

    def __init__(self, ball_count: int, capacity: int):
        self.capacity = capacity
        self.start = scalars(ti.i32, ball_count + 1)
        self.count = scalars(ti.i32, ball_count)
        self.hv = vectors(capacity, 2)
        self.hi = scalars(ti.i32, capacity, 2)

    def arrays(self) -> list:
        return [self.start, self.count, self.hv, self.hi]


@ti.kernel
def stash_history(start: I1, count: I1, sv: V2, si: I2, ball_count: ti.i32, stash_start: I1, stash_count: I1,
                  hv: V2, hi: I2):
    """Copy each row's place, listed partners, history and active flags into the stash."""
    for i in range(ball_count + 1):
        stash_start[i] = start[i]
    for i in range(ball_count):
        stash_count[i] = count[i]
        for s in range(start[i], start[i] + count[i]):
            hv[s, SHEAR] = sv[s, SHEAR]
            hv[s, ROLL] = sv[s, ROLL]
            hi[s, PARTNER] = si[s, PARTNER]
            hi[s, ACTIVE] = si[s, ACTIVE]


class ReverseList:
    """For each particle q, rev[q, 0] = how many slots name it as partner, rev[q, 1:] the load
    entries of those slots (ContactSlots), consecutive, in ascending slot order; first (P + 1,)
    the first entry of each particle (an exclusive prefix sum of the counts), block_offset the
    sum's. count and entry are host views."""

    def __init__(self, particle_count: int, capacity: int):
        self.capacity = capacity
        self.rev = scalars(ti.i32, particle_count, capacity + 1)
        self.first = scalars(ti.i32, particle_count + 1)
        self.block_offset = scalars(ti.i32, _blocks(particle_count) + 1)
        self.count = View(self.rev, cols=0)
        self.entry = View(self.rev, cols=slice(1, None))


class CellGrid:
    """Particles sorted by cell: cell_start (C+1,), cell_particles (P,), cell_of (P,)."""

    def __init__(self, particle_count: int, cell_count: int):
        self.cell_count = cell_count
        self.cell_of = scalars(ti.i32, particle_count)
        self.cell_start = scalars(ti.i32, cell_count + 1)
        self.cell_fill = scalars(ti.i32, cell_count)
        self.block_offset = scalars(ti.i32, _blocks(cell_count) + 1)
        self.cell_particles = scalars(ti.i32, particle_count)


def _blocks(n: int) -> int:
    return (n + SCAN_BLOCK - 1) // SCAN_BLOCK


@ti.func
def exclusive_scan(values: ti.template(), n: ti.i32, block_offset: ti.template()):
    """values[0..n) counts -> their exclusive prefix sums in place, values[n] = the total.

    Blocked: within blocks of SCAN_BLOCK in parallel, then over the block totals, then the
    block offsets added back (the same result on every run). block_offset: ceil(n / SCAN_BLOCK)
    + 1 entries, the first zero. Call at a kernel's top level (its loops are the kernel's parallel loops).
    """
    blocks = (n + SCAN_BLOCK - 1) // SCAN_BLOCK
    for b in range(blocks):
        running = 0
        for c in range(b * SCAN_BLOCK, ti.min(n, (b + 1) * SCAN_BLOCK)):
            value = values[c]
            values[c] = running
            running += value
        block_offset[b + 1] = running
    ti.loop_config(serialize=True)
    for b in range(blocks):
        block_offset[b + 1] += block_offset[b]
    for c in range(n):
        values[c] += block_offset[c // SCAN_BLOCK]
    values[n] = block_offset[blocks]


@ti.kernel
def bounding_box(px: P2, particle_count: ti.i32, box: F1):
    """box = (xmin, ymin, zmin, xmax, ymax, zmax) [m] of the particle centres (px[X, :])."""
    # Kernel-scope extremes: Taichi keeps a copy per worker and combines them after the loop
    # (atomics on box itself contend for one cache line across the threads: 3.3 ms at 50,000 balls).
    xmin, ymin, zmin = ti.f64(1e300), ti.f64(1e300), ti.f64(1e300)
    xmax, ymax, zmax = ti.f64(-1e300), ti.f64(-1e300), ti.f64(-1e300)
    for i in range(particle_count):
        x = px[X, i]
        ti.atomic_min(xmin, x[0])
        ti.atomic_min(ymin, x[1])
        ti.atomic_min(zmin, x[2])
        ti.atomic_max(xmax, x[0])
        ti.atomic_max(ymax, x[1])
        ti.atomic_max(zmax, x[2])
    box[0], box[1], box[2] = xmin, ymin, zmin
    box[3], box[4], box[5] = xmax, ymax, zmax


@ti.func
def cell_coords(x: pos3, origin: pos3, cell_size: ti.f64, dims: ivec3) -> ivec3:
    cell = ti.cast(ti.floor((x - origin) / cell_size), ti.i32)
    return ti.math.clamp(cell, 0, dims - 1)


@ti.func
def cell_index(cell: ivec3, dims: ivec3) -> ti.i32:
    return (cell[2] * dims[1] + cell[1]) * dims[0] + cell[0]


@ti.kernel
def bin_particles(px: P2, particle_count: ti.i32, cell_count: ti.i32, origin: pos3, cell_size: ti.f64,
                  dims: ivec3, cell_of: I1, cell_start: I1, cell_fill: I1, block_offset: I1, cell_particles: I1):
    """Counting sort of particles by cell; ascending particle index within a cell."""
    for c in range(cell_count):
        cell_start[c] = 0
        cell_fill[c] = 0
    for i in range(particle_count):
        flat = cell_index(cell_coords(px[X, i], origin, cell_size, dims), dims)
        cell_of[i] = flat
        ti.atomic_add(cell_start[flat], 1)
    exclusive_scan(cell_start, cell_count, block_offset)
    for i in range(particle_count):
        cell = cell_of[i]
        cell_particles[cell_start[cell] + ti.atomic_add(cell_fill[cell], 1)] = i
    sort_each_cell(cell_start, cell_particles, cell_count)


@ti.func
def sort_each_cell(cell_start: ti.template(), cell_particles: ti.template(), cell_count: ti.i32):
    """Insertion sort of each (short) cell's particles by index, so the order never depends on the
    scatter's thread scheduling. Call at a kernel's top level (its loop is the kernel's parallel loop)."""
    for c in range(cell_count):
        start, end = cell_start[c], cell_start[c + 1]
        for k in range(start + 1, end):
            value = cell_particles[k]
            m = k - 1
            while m >= start and cell_particles[m] > value:
                cell_particles[m + 1] = cell_particles[m]
                m -= 1
            cell_particles[m + 1] = value


@ti.func
def cell_row_span(home: ivec3, dy: ti.i32, dz: ti.i32, dims: ivec3, cell_start: ti.template()):
    """(first, end) in cell_particles of the cells home + (-1..1, dy, dz) inside the grid: three
    cells along x have consecutive indices (cell_index), so their particles are one run, in the
    order a cell-by-cell visit takes them. first == end when the row is outside the grid."""
    first, end = 0, 0
    y, z = home[1] + dy, home[2] + dz
    if y >= 0 and y < dims[1] and z >= 0 and z < dims[2]:
        first = cell_start[cell_index(ivec3(ti.max(home[0] - 1, 0), y, z), dims)]
        end = cell_start[cell_index(ivec3(ti.min(home[0] + 1, dims[0] - 1), y, z), dims) + 1]
    return first, end


@ti.kernel
def count_rows(px: P2, ps: R2, ball_count: ti.i32, skin: ti.f64, origin: pos3, cell_size: ti.f64, dims: ivec3,
               cell_start: I1, cell_particles: I1, start: I1, block_offset: I1, found: I2):
    """start <- each row's room: the partners q > i within (1 + COUNT_MARGIN) (r_i + r_q + skin),
    placed by an exclusive prefix sum (start[ball_count] = slots needed); found[i, :room] <- those
    partners in the order found, for a room of at most FOUND_PER_BALL."""
    for i in range(ball_count):
        xi = px[X, i]
        ri = ps[RADIUS, i]
        home = cell_coords(xi, origin, cell_size, dims)
        n = 0
        for dz, dy in ti.static(ti.ndrange((-1, 2), (-1, 2))):
            first, end = cell_row_span(home, dy, dz, dims, cell_start)
            for s in range(first, end):
                q = cell_particles[s]
                cutoff = (ri + ps[RADIUS, q] + skin) * ti.f64(1.0 + COUNT_MARGIN)
                if q > i and (px[X, q] - xi).norm_sqr() < cutoff * cutoff:
                    if n < FOUND_PER_BALL:
                        found[i, n] = q
                    n += 1
        start[i] = n
    exclusive_scan(start, ball_count, block_offset)


@ti.func
def place_partner(px: ti.template(), ps: ti.template(), skin: ti.f64, i: ti.i32, xi: pos3, ri: float, q: ti.i32,
                  base: ti.i32, room: ti.i32, n: ti.i32, old_start: ti.template(), old_count: ti.template(),
                  old_sv: ti.template(), old_si: ti.template(), sv: ti.template(), si: ti.template(),
                  short: ti.template()) -> ti.i32:
    """fill_rows for one candidate q of ball i: when within r_i + r_q + skin, write it to slot base + n
    with the history the old row held for it; return the row's new length."""
    cutoff = ri + ps[RADIUS, q] + skin
    if (px[X, q] - xi).norm_sqr() < cutoff * cutoff:
        if n < room:
            write_slot(base + n, i, q, old_start, old_count, old_sv, old_si, sv, si)
            n += 1
        else:
            short[0] = 1
    return n


@ti.func
def write_slot(slot: ti.i32, i: ti.i32, q: ti.i32, old_start: ti.template(), old_count: ti.template(),
               old_sv: ti.template(), old_si: ti.template(), sv: ti.template(), si: ti.template()):
    """Slot ``slot`` <- the pair (i, q) with the history ball i's old row held for q (none if it was
    not listed)."""
    si[slot, PARTNER] = q
    si[slot, OWNER] = i
    for v in ti.static(range(2)):
        sv[slot, v] = vec3(0.0)
    si[slot, ACTIVE] = 0
    for k in range(old_start[i], old_start[i] + old_count[i]):
        if old_si[k, PARTNER] == q:
            sv[slot, SHEAR] = old_sv[k, SHEAR]
            sv[slot, ROLL] = old_sv[k, ROLL]
            si[slot, ACTIVE] = old_si[k, ACTIVE]


@ti.kernel
def fill_rows(px: P2, ps: R2, ball_count: ti.i32, skin: ti.f64, origin: pos3, cell_size: ti.f64, dims: ivec3,
              cell_start: I1, cell_particles: I1, found: I2, old_start: I1, old_count: I1, old_sv: V2, old_si: I2,
              start: I1, count: I1, sv: V2, si: I2, short: I1):
    """Write each ball's row (rows placed by count_rows): partners q > i within r_i + r_q + skin,
    from count_rows' candidates where it kept them all (found), from the cells otherwise.

    History is copied from the old row (a HistoryStash: old_sv holds [SHEAR, ROLL]) when the
    pair was already listed, and the row's unused room is cleared (the rebuild then clears the
    loads, and the contact kernel fills those of the active slots). short[0] <- 1 when a row found more partners
    than its room (never, by COUNT_MARGIN; the host treats it as an internal error).
    """
    # A plain flag, not a kernel-scope counter: with a counter summed inside this loop the
    # SPIR-V backends (seen on Mesa's CPU Vulkan driver) lost the rows' count[i] writes.
    short[0] = 0
    for i in range(ball_count):
        xi = px[X, i]
        ri = ps[RADIUS, i]
        base = start[i]
        room = start[i + 1] - base
        n = 0
        if room <= FOUND_PER_BALL:
            for c in range(room):
                n = place_partner(px, ps, skin, i, xi, ri, found[i, c], base, room, n, old_start, old_count,
                                  old_sv, old_si, sv, si, short)
        else:
            home = cell_coords(xi, origin, cell_size, dims)
            for dz, dy in ti.static(ti.ndrange((-1, 2), (-1, 2))):
                first, end = cell_row_span(home, dy, dz, dims, cell_start)
                for s in range(first, end):
                    q = cell_particles[s]
                    if q > i:
                        n = place_partner(px, ps, skin, i, xi, ri, q, base, room, n, old_start, old_count,
                                          old_sv, old_si, sv, si, short)
        count[i] = n
        for slot in range(base + n, base + room):
            for v in ti.static(range(2)):
                sv[slot, v] = vec3(0.0)
            si[slot, PARTNER] = 0
            si[slot, ACTIVE] = 0
            si[slot, OWNER] = i


@ti.kernel
def build_reverse(start: I1, count: I1, si: I2, ball_count: ti.i32, particle_count: ti.i32, rev: I2, first: I1,
                  block_offset: I1, needed: I1):
    """For each particle, the slots naming it as partner in ascending slot order; then number their
    load entries (ContactSlots): consecutive for each particle, the particles in index order. rev
    lists the entries, si[slot, ENTRY] and si[entry, SOURCE] map between the two."""
    capacity = rev.shape[1] - 1
    for q in range(particle_count):
        rev[q, 0] = 0
    # One thread per slot, not a loop over each row's count: Mesa's CPU Vulkan
    # driver loses atomic increments made inside loops whose trip count differs
    # between threads (the order is restored by the sort below either way).
    for slot in range(start[ball_count]):
        i = si[slot, OWNER]
        if slot < start[i] + count[i]:
            q = si[slot, PARTNER]
            m = ti.atomic_add(rev[q, 0], 1)
            if m < capacity:
                rev[q, 1 + m] = slot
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
    for q in range(particle_count):
        first[q] = rev[q, 0]
    exclusive_scan(first, particle_count, block_offset)
    for q in range(particle_count):
        for k in range(rev[q, 0]):
            entry = first[q] + k
            slot = rev[q, 1 + k]
            si[slot, ENTRY] = entry
            si[entry, SOURCE] = slot
            rev[q, 1 + k] = entry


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
        self._row_blocks = None  # block totals of the rows' prefix sum
        self.found = None  # count_rows' candidates for fill_rows, (balls, FOUND_PER_BALL)
        self.rebuild_count = 0

    def layout(self, px) -> tuple[np.ndarray, float, np.ndarray]:
        """(origin (3,) [m], cell size [m], cells per axis (3,)) of the grid for the positions now."""
        bounding_box(px, self.particle_count, self._box)
        box = self._box.to_numpy()
        if not np.all(np.isfinite(box)):
            raise FloatingPointError("particle positions are not finite")
        extent = np.maximum(box[3:] - box[:3], 0.0)
        cell_size = max(self.min_cell, float(extent.max()) / (MAX_CELLS_PER_AXIS - 1))
        dims = np.maximum(np.floor(extent / cell_size).astype(np.int64) + 1, 1)
        return box[:3], cell_size, dims

    def rebuild(self, px, ps, ball_count: int, slots: ContactSlots, reverse: ReverseList,
                layout: tuple | None = None) -> tuple[ContactSlots, ReverseList]:
        """Rebuild ``slots`` in place (history carried over) and its reverse list; return them, or
        larger ones where they overflowed.

        px, ps: the State's positions (px[X, :]) and packed particle scalars (radii ps[RADIUS, :]);
        layout: ``layout(px)`` when the caller has it already.
        """
        origin, cell_size, dims = self.layout(px) if layout is None else layout
        cell_count = int(np.prod(dims))
        if self.grid is None or self.grid.cell_count < cell_count:
            self.grid = CellGrid(self.particle_count, max(cell_count, 2 * (self.grid.cell_count if self.grid else 0)))
        grid = self.grid
        o = pos3(*origin)
        d = ti.math.ivec3(*dims.tolist())
        bin_particles(px, self.particle_count, cell_count, o, cell_size, d, grid.cell_of, grid.cell_start,
                      grid.cell_fill, grid.block_offset, grid.cell_particles)
        if self.stash is None or self.stash.capacity != slots.capacity:
            self.stash = HistoryStash(ball_count, slots.capacity)
        stash = self.stash
        stash_history(slots.start, slots.count, slots.sv, slots.si, ball_count, stash.start, stash.count, stash.hv,
                      stash.hi)
        if self._row_blocks is None or self._row_blocks.shape[0] < _blocks(ball_count) + 1:
            self._row_blocks = scalars(ti.i32, _blocks(ball_count) + 1)
        if self.found is None or self.found.shape[0] < ball_count:
            self.found = scalars(ti.i32, ball_count, FOUND_PER_BALL)
        grid_args = (px, ps, ball_count, self.skin, o, cell_size, d, grid.cell_start, grid.cell_particles)
        count_rows(*grid_args, slots.start, self._row_blocks, self.found)
        needed = slots.used()
        if needed > slots.capacity:  # the stash still holds the old list
            grown = ContactSlots(ball_count, _grown(needed))
            count_rows(*grid_args, grown.start, self._row_blocks, self.found)
            slots = grown
        fill_rows(*grid_args, self.found, stash.start, stash.count, stash.hv, stash.hi, slots.start, slots.count,
                  slots.sv, slots.si, self._needed)
        if read(self._needed, 0):
            raise RuntimeError("neighbour rows: the writing pass found more partners than the counting pass")
        return self._renumbered(slots, reverse)

    def _renumbered(self, slots: ContactSlots, reverse: ReverseList) -> tuple[ContactSlots, ReverseList]:
        """The end of a rebuild: the loads cleared (their entries are numbered anew, and an inactive
        slot's must read zero), the reverse list and the entries made for the new list."""
        slots.sl.fill(0.0)
        self.rebuild_count += 1
        return slots, self.reverse_for(slots, reverse)

    def reverse_for(self, slots: ContactSlots, reverse: ReverseList) -> ReverseList:
        """Rebuild only the reverse list (after restoring slots from a checkpoint)."""
        capacity = reverse.capacity
        while True:
            rev = reverse if capacity == reverse.capacity else ReverseList(self.particle_count, capacity)
            build_reverse(slots.start, slots.count, slots.si, slots.ball_count, self.particle_count, rev.rev,
                          rev.first, rev.block_offset, self._needed)
            needed = int(read(self._needed, 0))
            if needed <= capacity:
                return rev
            capacity = _grown(needed)


def _grown(needed: int) -> int:
    """Capacity after an overflow: a quarter more than asked, at least 4 more."""
    return max(needed + 4, int(math.ceil(needed * 1.25)))
