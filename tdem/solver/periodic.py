"""The periodic cell: Lees-Edwards images of a box sheared in its height and stretched along it.

The cell is a box of fixed sides Lx, Ly and a third edge s = (sx, sy, sz): the
image of a ball at x across the top is x + s, across the sides x + Lx or + Ly.
sz is the cell's height, (sx, sy) the accumulated shear offset of the top images
over the bottom ones. The cell deforms by the velocity gradient G = (dvx/dz,
dvy/dz, dvz/dz) (Control.gradient; Yade's cell.velGrad with only its third
column): the stages set it, a shear by Gxz and Gyz, a height servo by Gzz.

Balls carry the velocity relative to the affine field (Yade's homoDeform
position update): each step x <- x + dt (v + G x_z) and s <- s + dt G sz,
so a pair's branch d = x_q + image - x_i moves affinely as dd/dt = v_q - v_i + G d_z,
and the contact law sees that relative velocity. Local damping acts on v alone:
the mean flow is not resisted. Momentum (sum of m v) is kept by every contact.

Positions are wrapped into [0, Lx) x [0, Ly) x [0, sz) only at neighbour
rebuilds; between them a ball may stray by less than half the skin. Each slot
holds its pair's image then (a code 0..26: (kx + 1) + 3 (ky + 1) + 9 (kz + 1),
the image x_q + kx Lx + ky Ly + kz s nearest to x_i), fixed until the next
rebuild, while s itself moves on. Contact history is carried by pair key, so a
pair that changes image keeps its springs. ``unwrap`` counts, per ball, the
cell edges wrapping took off its position (nx, ny, nz): its unwrapped position
is x + nx Lx + ny Ly + nz s with the cell's s now (a ball that crossed the top
is seen from the cell it left as an image that moves on with that cell's top),
for displacements across the boundaries.

The rebuild trigger adds to the balls' largest displacement half the cell
edge's change since the rebuild: a pair across the top moves apart by its
balls' displacements and by the change of s.
"""

import functools

import numpy as np
import taichi as ti

from tdem.solver import laws
from tdem.solver.launch import launcher, read
from tdem.solver.neighbors import (ACTIVE, COUNT_MARGIN, ENTRY, FORCE, OWNER, PARTNER, CellGrid, ContactSlots,
                                   HistoryStash, NeighborSearch, ReverseList, _blocks, _grown, exclusive_scan,
                                   sort_each_cell, stash_history, write_slot)
from tdem.solver.storage import F1, F2, I1, I2, MASS, P1, P2, R2, RADIUS, V2, X, View, pos3, scalars, vectors64

vec3 = ti.math.vec3
ivec3 = ti.math.ivec3

# State cell array (f64): side lengths, the third edge (shear offset x, y and the height), and the
# third edge at the last rebuild (the rebuild trigger's reference: a checkpoint carries it).
LX, LY, SX, SY, SZ = range(5)
REF_EDGE = 5
CELL_VALUES = 8
# Control.values (f64) from GRADIENT: dvx/dz, dvy/dz, dvz/dz of the affine field [1/s].
GRADIENT = 4
# Cells per side the search needs: a 3-cell stencil that wraps visits three distinct cells.
MIN_CELLS = 3
MAX_CELLS_PER_AXIS = 256


@ti.func
def image_shift(code: ti.i32, cell: ti.template()) -> pos3:
    """The translation of image ``code`` (module docstring) in the cell now [m]."""
    kx = code % 3 - 1
    ky = (code // 3) % 3 - 1
    kz = code // 9 - 1
    return pos3(kx * cell[LX] + kz * cell[SX], ky * cell[LY] + kz * cell[SY], kz * cell[SZ])


@ti.func
def affine_velocity(control: ti.template(), z: ti.f64) -> pos3:
    """The affine field's velocity at height z (or across a branch of z component z) [m/s] (f64)."""
    return pos3(control[GRADIENT], control[GRADIENT + 1], control[GRADIENT + 2]) * z


@ti.func
def nearest_image(d: pos3, cell: ti.template()):
    """(d + the translation of the image nearest along each edge in turn, its code) for a branch d:
    the top images first (sheared), then the sides. Unique for pairs within a third of each side."""
    kz = -ti.round(d[2] / cell[SZ])
    e = d + kz * pos3(cell[SX], cell[SY], cell[SZ])
    kx = -ti.round(e[0] / cell[LX])
    ky = -ti.round(e[1] / cell[LY])
    e[0] += kx * cell[LX]
    e[1] += ky * cell[LY]
    code = ti.cast(kx + 1.0, ti.i32) + 3 * ti.cast(ky + 1.0, ti.i32) + 9 * ti.cast(kz + 1.0, ti.i32)
    return e, code


@ti.func
def advance_cell(cell: ti.template(), control: ti.template(), dt: ti.f64):
    """s <- s + dt G sz (one serial task, after the balls: they moved with the old sz)."""
    ti.loop_config(serialize=True)
    for _ in range(1):
        height = cell[SZ]
        cell[SX] += dt * control[GRADIENT] * height
        cell[SY] += dt * control[GRADIENT + 1] * height
        cell[SZ] += dt * control[GRADIENT + 2] * height


@ti.kernel
def wrap_balls(px: P2, unwrap: P1, cell: F1, ball_count: ti.i32):
    """Every ball back into [0, Lx) x [0, Ly) x [0, sz); the edges it loses are counted in unwrap.
    The third edge now becomes the rebuild trigger's reference."""
    for i in range(ball_count):
        x = px[X, i]
        kz = ti.floor(x[2] / cell[SZ])
        shift = kz * pos3(cell[SX], cell[SY], cell[SZ])
        x -= shift
        kx = ti.floor(x[0] / cell[LX])
        ky = ti.floor(x[1] / cell[LY])
        side = pos3(kx * cell[LX], ky * cell[LY], 0.0)
        x -= side
        px[X, i] = x
        unwrap[i] += pos3(kx, ky, kz)
    ti.loop_config(serialize=True)
    for _ in range(1):
        for k in ti.static(range(3)):
            cell[REF_EDGE + k] = cell[SX + k]


class PeriodicCell:
    """The cell's device state: ``cell`` (CELL_VALUES,) f64 and ``unwrap`` (B,) vec3 edge counts (module
    docstring). A model without a cell keeps one-entry arrays (the step kernel's signature is the
    same for all) and no views."""

    def __init__(self, model):
        periodic = model.cell is not None
        self.periodic = periodic
        self.cell = scalars(ti.f64, CELL_VALUES)
        self.unwrap = vectors64(model.ball_count if periodic else 1)
        if periodic:
            lx, ly, lz = model.cell
            self.cell.from_numpy(np.array([lx, ly, 0.0, 0.0, lz, 0.0, 0.0, lz]))

    def views(self) -> dict:
        """Checkpoint names of the cell's quantities (none without a cell)."""
        if not self.periodic:
            return {}
        return {"cell_edges": View(self.cell), "ball_unwrap": View(self.unwrap, per_ball=True)}

    def ball_arrays(self) -> list:
        return [(self.unwrap, 0)] if self.periodic else []

    def edges(self) -> np.ndarray:
        """(5,) the cell now: Lx, Ly, sx, sy, sz [m] (element reads, no launch)."""
        return np.array([read(self.cell, k) for k in range(SZ + 1)])

    def edge_drift(self) -> float:
        """|s - s at the last rebuild| [m] (six element reads)."""
        return float(np.linalg.norm([read(self.cell, SX + k) - read(self.cell, REF_EDGE + k) for k in range(3)]))


def unwrap_offsets(counts: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(B, 3) what to add to wrapped positions for unwrapped ones [m], from the edge counts (B, 3)
    and the cell's edges (Lx, Ly, sx, sy, sz) now."""
    nx, ny, nz = np.asarray(counts, np.float64).T
    lx, ly, sx, sy, sz = edges
    return np.column_stack([nx * lx + nz * sx, ny * ly + nz * sy, nz * sz])


def image_shifts(codes: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """(C, 3) translations of image codes in a cell ``edges`` (host twin of image_shift) [m]."""
    codes = np.asarray(codes, np.int64)
    kx, ky, kz = codes % 3 - 1, (codes // 3) % 3 - 1, codes // 9 - 1
    lx, ly, sx, sy, sz = edges
    return np.column_stack([kx * lx + kz * sx, ky * ly + kz * sy, kz * sz])


# ---------------------------------------------------------------------------------------------
# neighbour search across the boundaries


@ti.func
def cell_of(x: pos3, cell_size: pos3, dims: ivec3) -> ivec3:
    return ti.math.clamp(ti.cast(ti.floor(x / cell_size), ti.i32), 0, dims - 1)


@ti.func
def flat_index(c: ivec3, dims: ivec3) -> ti.i32:
    return (c[2] * dims[1] + c[1]) * dims[0] + c[0]


@ti.kernel
def bin_wrapped(px: P2, ball_count: ti.i32, cell_count: ti.i32, cell_size: pos3, dims: ivec3, cell_of_ball: I1,
                cell_start: I1, cell_fill: I1, block_offset: I1, cell_particles: I1):
    """Counting sort of the (wrapped) balls by cell; ascending index within a cell."""
    for c in range(cell_count):
        cell_start[c] = 0
        cell_fill[c] = 0
    for i in range(ball_count):
        flat = flat_index(cell_of(px[X, i], cell_size, dims), dims)
        cell_of_ball[i] = flat
        ti.atomic_add(cell_start[flat], 1)
    exclusive_scan(cell_start, cell_count, block_offset)
    for i in range(ball_count):
        c = cell_of_ball[i]
        cell_particles[cell_start[c] + ti.atomic_add(cell_fill[c], 1)] = i
    sort_each_cell(cell_start, cell_particles, cell_count)


COUNT, FILL = 0, 1  # row_partners' modes


@ti.func
def row_partners(mode: ti.template(), px: ti.template(), ps: ti.template(), cell: ti.template(), i: ti.i32,
                 skin: ti.f64, cell_size: pos3, dims: ivec3, cell_start: ti.template(), cell_particles: ti.template(),
                 base: ti.i32, room: ti.i32, old_start: ti.template(), old_count: ti.template(),
                 old_sv: ti.template(), old_si: ti.template(), sv: ti.template(), si: ti.template(),
                 image: ti.template(), short: ti.template()) -> ti.i32:
    """Ball i's partners q > i with an image within r_i + r_q + skin: counted (COUNT, the cutoff
    widened by COUNT_MARGIN), or written to slots base .. base + room - 1 with their image code and
    the history the old row held for them (FILL). Returns how many.

    For each image row kz of the top, the cells around x_i - kz s (wrapped along the sides) hold
    the balls whose kz image is near x_i; the sides wrap, the top and bottom do not. A ball is
    taken in the row of its nearest image only, so no pair is listed twice.
    """
    xi = px[X, i]
    ri = ps[RADIUS, i]
    margin = ti.f64(COUNT_MARGIN if ti.static(mode == COUNT) else 0.0)
    n = 0
    for row in ti.static(range(3)):
        kz = row - 1
        p = xi - kz * pos3(cell[SX], cell[SY], cell[SZ])
        p[0] -= ti.floor(p[0] / cell[LX]) * cell[LX]
        p[1] -= ti.floor(p[1] / cell[LY]) * cell[LY]
        home = ti.cast(ti.floor(p / cell_size), ti.i32)
        hx = ti.math.clamp(home[0], 0, dims[0] - 1)
        hy = ti.math.clamp(home[1], 0, dims[1] - 1)
        for dz in ti.static(range(-1, 2)):
            z = home[2] + dz
            if z >= 0 and z < dims[2]:
                for dy, dx in ti.static(ti.ndrange((-1, 2), (-1, 2))):
                    c = flat_index(ivec3((hx + dx + dims[0]) % dims[0], (hy + dy + dims[1]) % dims[1], z), dims)
                    for k in range(cell_start[c], cell_start[c + 1]):
                        q = cell_particles[k]
                        if q > i:
                            d, code = nearest_image(px[X, q] - xi, cell)
                            cutoff = (ri + ps[RADIUS, q] + skin) * (1.0 + margin)
                            if code // 9 == row and d.norm_sqr() < cutoff * cutoff:
                                if ti.static(mode == FILL):
                                    if n < room:
                                        write_slot(base + n, i, q, old_start, old_count, old_sv, old_si, sv, si)
                                        image[base + n] = code
                                    else:
                                        short[0] = 1
                                n += 1
    return n


@ti.kernel
def count_rows_periodic(px: P2, ps: R2, cell: F1, ball_count: ti.i32, skin: ti.f64, cell_size: pos3, dims: ivec3,
                        cell_start: I1, cell_particles: I1, start: I1, block_offset: I1):
    """start <- each row's room (partners within (1 + COUNT_MARGIN) of their cutoff), prefix-summed."""
    for i in range(ball_count):
        start[i] = row_partners(COUNT, px, ps, cell, i, skin, cell_size, dims, cell_start, cell_particles, 0, 0,
                                start, start, px, start, px, start, start, start)
    exclusive_scan(start, ball_count, block_offset)


@ti.kernel
def fill_rows_periodic(px: P2, ps: R2, cell: F1, ball_count: ti.i32, skin: ti.f64, cell_size: pos3, dims: ivec3,
                       cell_start: I1, cell_particles: I1, old_start: I1, old_count: I1, old_sv: V2, old_si: I2,
                       start: I1, count: I1, sv: V2, si: I2, image: I1, short: I1):
    """Write each ball's row (placed by count_rows_periodic) and clear its unused room
    (tdem.solver.neighbors.fill_rows, across the boundaries)."""
    short[0] = 0
    for i in range(ball_count):
        base = start[i]
        room = start[i + 1] - base
        n = row_partners(FILL, px, ps, cell, i, skin, cell_size, dims, cell_start, cell_particles, base, room,
                         old_start, old_count, old_sv, old_si, sv, si, image, short)
        count[i] = ti.min(n, room)
        for slot in range(base + ti.min(n, room), base + room):
            for v in ti.static(range(2)):
                sv[slot, v] = vec3(0.0)
            si[slot, PARTNER] = 0
            si[slot, ACTIVE] = 0
            si[slot, OWNER] = i
            image[slot] = 13  # the pair inside the cell


class PeriodicSearch(NeighborSearch):
    """The neighbour search of a periodic cell: a grid that tiles the cell exactly (at least
    MIN_CELLS a side, each at least the largest cutoff), rows of partners across the boundaries."""

    def __init__(self, ball_count: int, max_radius: float, skin: float):
        super().__init__(ball_count, max_radius, skin)
        self.ball_count = ball_count
        self._row_blocks = scalars(ti.i32, _blocks(ball_count) + 1)

    def cell_layout(self, edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(cell size (3,) [m], cells per side (3,)) of the grid for the cell ``edges`` now."""
        lx, ly, _, _, sz = edges
        sides = np.array([lx, ly, sz])
        dims = np.minimum(np.floor(sides / self.min_cell).astype(np.int64), MAX_CELLS_PER_AXIS)
        if np.any(dims < MIN_CELLS):
            raise ValueError(f"the periodic cell ({1e3 * lx:.3g} x {1e3 * ly:.3g} x {1e3 * sz:.3g} mm) is less "
                             f"than {MIN_CELLS} times the largest cutoff ({1e3 * self.min_cell:.3g} mm: the largest "
                             f"diameter plus the skin) along a side: a ball would meet two images of another")
        return sides / dims, dims

    def rebuild_cell(self, px, ps, cell, edges: np.ndarray, slots: ContactSlots,
                     reverse: ReverseList) -> tuple[ContactSlots, ReverseList]:
        """Rebuild ``slots`` (history carried over) from wrapped positions and its reverse list; return
        them, or larger ones where they overflowed."""
        cell_size, dims = self.cell_layout(edges)
        cell_count = int(np.prod(dims))
        if self.grid is None or self.grid.cell_count < cell_count:
            self.grid = CellGrid(self.ball_count, max(cell_count, 2 * (self.grid.cell_count if self.grid else 0)))
        grid = self.grid
        size, d = pos3(*cell_size.tolist()), ivec3(*dims.tolist())
        bin_wrapped(px, self.ball_count, cell_count, size, d, grid.cell_of, grid.cell_start, grid.cell_fill,
                    grid.block_offset, grid.cell_particles)
        if self.stash is None or self.stash.capacity != slots.capacity:
            self.stash = HistoryStash(self.ball_count, slots.capacity)
        stash = self.stash
        stash_history(slots.start, slots.count, slots.sv, slots.si, self.ball_count, stash.start, stash.count,
                      stash.hv, stash.hi)
        grid_args = (px, ps, cell, self.ball_count, self.skin, size, d, grid.cell_start, grid.cell_particles)
        count_rows_periodic(*grid_args, slots.start, self._row_blocks)
        needed = slots.used()
        if needed > slots.capacity:
            grown = ContactSlots(self.ball_count, _grown(needed), periodic=True)
            count_rows_periodic(*grid_args, grown.start, self._row_blocks)
            slots = grown
        fill_rows_periodic(*grid_args, stash.start, stash.count, stash.hv, stash.hi, slots.start, slots.count,
                           slots.sv, slots.si, slots.image, self._needed)
        if read(self._needed, 0):
            raise RuntimeError("neighbour rows: the writing pass found more partners than the counting pass")
        return self._renumbered(slots, reverse)


# ---------------------------------------------------------------------------------------------
# the cell's stress

BLOCK = 64  # rows per block of the deterministic partial sums
STRESS_VALUES = 10  # sum of f (x) d (9, row-major), then the servo stiffness sum


@functools.cache
def cell_stress_kernel(law_key: str):
    """The cell-stress kernel of a law key (the ball-ball law closed over: a graph takes no templates)."""
    law = laws.family_laws(law_key)[laws.BALL_BALL]

    @ti.kernel
    def cell_stress(px: P2, ps: R2, start: I1, count: I1, sl: V2, si: I2, image: I1, cell: F1, params: R2,
                    ball_count: ti.i32, blocks_out: F2, out: F1):
        """out[0:9] <- sum over contacts of f (x) d, f the force on the partner and d the branch from the
        row's ball to the partner's image [N m]; out[9] <- sum of kn (n_z d_z)^2 [N m^2] (the servo's
        stiffness, tdem.apparatus.cell). Block partial sums, then in block order (deterministic)."""
        blocks = (ball_count + BLOCK - 1) // BLOCK
        for b in range(blocks):
            fd = ti.Matrix.zero(ti.f64, 3, 3)
            stiffness = ti.f64(0.0)
            for i in range(b * BLOCK, ti.min(ball_count, (b + 1) * BLOCK)):
                xi = px[X, i]
                for k in range(start[i], start[i] + count[i]):
                    if si[k, ACTIVE] == 1:
                        q = si[k, PARTNER]
                        d = px[X, q] + image_shift(image[k], cell) - xi
                        fd += sl[si[k, ENTRY], FORCE].outer_product(d)
                        kn = ti.static(law.constants)(params, laws.BALL_BALL, ps[RADIUS, i], ps[RADIUS, q],
                                                      ps[MASS, i], ps[MASS, q]).kn
                        length = d.norm()
                        if length > 0.0:
                            stiffness += kn * (d[2] * d[2] / length) ** 2
            for r, c in ti.static(ti.ndrange(3, 3)):
                blocks_out[b, 3 * r + c] = fd[r, c]
            blocks_out[b, 9] = stiffness
        ti.loop_config(serialize=True)
        for _ in range(1):  # one serial task (its locals never cross a task boundary: SPIR-V backends)
            for v in range(STRESS_VALUES):
                total = ti.f64(0.0)
                for b in range(blocks):
                    total += blocks_out[b, v]
                out[v] = total

    return cell_stress


class CellStress:
    """The cell's contact stress in one launch and one read-back (tdem.apparatus.cell reads it)."""

    def __init__(self, ball_count: int):
        self.blocks = scalars(ti.f64, (ball_count + BLOCK - 1) // BLOCK, STRESS_VALUES)
        self.out = scalars(ti.f64, STRESS_VALUES)

    def sums(self, sim) -> tuple[np.ndarray, float]:
        """((3, 3) sum of f (x) d [N m], sum of kn (n_z d_z)^2 [N m^2]) of the contacts now."""
        s, m = sim.state, sim.model
        slots = s.slots
        launcher(cell_stress_kernel(m.law_key))(s.px, s.ps, slots.start, slots.count, slots.sl, slots.si, slots.image,
                                      s.cell.cell, sim.control.params, m.ball_count, self.blocks, self.out)
        out = self.out.to_numpy()
        return out[:9].reshape(3, 3), float(out[9])
