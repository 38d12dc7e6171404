"""Balls kept near their neighbours in memory: moved into cell order when their order has decayed.

The contact loop reads each listed partner's position, velocity and spin, and
writes the pair's loads to the partner's entries. When balls that touch sit far apart in
memory, every such read misses the caches: a bed of 50,000 balls in a random
order steps about 1.9x slower than the same bed in lattice order (docs,
performance). Generation places balls in lattice order and a simple shear
keeps them there, but a run of balls listed in any order, or a flow that
mixes them, loses it.

At each neighbour rebuild (tdem.solver.simulation.Simulation.rebuild) of a bed that
lists at least MIN_PAIRS_PER_BALL partners a ball (a dense packing lists
three or more, a sparse cloud next to none: too few contacts for their
order to matter), one kernel counts the jumps: consecutive balls more than JUMP_CELLS
neighbour cells apart. With more than JUMP_FRACTION of them (a random order:
nearly all; a bed in lattice order, whatever its axes' order: the paper case
has 11-13 % from generation to 40 % shear) the order has decayed, and the
balls are moved into the neighbour grid's cell order (z-major) before the
list is rebuilt, a cell's balls in their current order (a stable sort), so
the order is a pure function of the state and runs stay bitwise repeatable.
Every array indexed by ball moves with the balls (the State's
particle arrays, each boundary's ``ball_arrays``), and the contact list is
rewritten with the new indices, each pair's history kept (negated where the
pair's two balls swap roles: the history is the load on the pair's second
piece). Host code sees balls by their ids throughout: the State's ball views
map them (tdem.solver.storage.BallOrder), and checkpoints hold the order.
``neighbors.reorder = false`` (Model.reorder) keeps the balls in the order
given.
"""


import numpy as np
import taichi as ti

from tdem.solver.launch import read
from tdem.solver.neighbors import ACTIVE, OWNER, PARTNER, ROLL, SHEAR
from tdem.solver.storage import I1, P2, X, scalars

REORDER_MIN_BALLS = 1024  # smaller beds fit in the caches whatever their order
MIN_PAIRS_PER_BALL = 0.5  # sparser beds (listed pairs per ball in the list being replaced) are left as they are
JUMP_CELLS = 2.0  # the next ball farther than this many neighbour cells away is a jump ...
JUMP_FRACTION = 0.5  # ... and the order has decayed with more jumps than this fraction of the balls


@ti.kernel
def count_jumps(px: P2, ball_count: ti.i32, jump: ti.f64, out: I1):
    """out[0] <- how many consecutive balls i, i + 1 are farther apart than ``jump`` [m]."""
    out[0] = 0
    for i in range(ball_count - 1):
        if (px[X, i + 1] - px[X, i]).norm_sqr() > jump * jump:
            ti.atomic_add(out[0], 1)


class Reorderer:
    """Decides at each rebuild whether the balls' order has decayed, and moves them into cell order.
    ``layout`` is the neighbour grid's (NeighborSearch.layout: origin, cell size, cells per axis)."""

    def __init__(self):
        self._count = scalars(ti.i32, 1)
        self.reorders = 0  # how many times this simulation moved its balls

    def decayed(self, px, slots, ball_count: int, layout) -> bool:
        """True when the balls should be moved into cell order before this rebuild (``slots``: the
        list it replaces)."""
        if ball_count < REORDER_MIN_BALLS or slots.used() < MIN_PAIRS_PER_BALL * ball_count:
            return False
        count_jumps(px, ball_count, JUMP_CELLS * layout[1], self._count)
        return read(self._count, 0) > JUMP_FRACTION * (ball_count - 1)

    def apply(self, state, layout, permutation: np.ndarray | None = None) -> bool:
        """Move the balls into cell order (or into ``permutation``: device index d then holds the ball
        now at permutation[d]; ``layout`` may then be None); False when they already are."""
        b = state.order.ball_count
        if permutation is None:
            permutation = cell_order(state.px.to_numpy()[X, :b], *layout)
        permutation = np.asarray(permutation, np.int64)
        if permutation.shape != (b,) or not np.array_equal(np.sort(permutation), np.arange(b)):
            raise ValueError(f"a ball permutation must hold each of 0 .. {b - 1} once")
        if np.array_equal(permutation, np.arange(b)):
            return False
        for array, axis in state.ball_arrays():
            permute_axis(array, axis, permutation, b)
        slots = state.slots
        moved = permuted_slots({name: getattr(slots, name).to_numpy() for name in ("start", "count")},
                               slots.sv.to_numpy(), slots.si.to_numpy(), permutation, b)
        for name, values in moved.items():
            getattr(slots, name).from_numpy(values)
        ids = np.arange(b) if state.order.ids is None else state.order.ids
        state.order.ids = ids[permutation]
        self.reorders += 1
        return True


def cell_index_of(position: np.ndarray, origin, cell_size: float, dims) -> np.ndarray:
    """(B,) each position's cell of the grid, z-major (tdem.solver.neighbors.cell_index, on the host)."""
    dims = np.asarray(dims, np.int64)
    cell = np.clip(np.floor((position - np.asarray(origin)) / cell_size).astype(np.int64), 0, dims - 1)
    return (cell[:, 2] * dims[1] + cell[:, 1]) * dims[0] + cell[:, 0]


def cell_order(position: np.ndarray, origin, cell_size: float, dims) -> np.ndarray:
    """(B,) the balls in cell order (the grid's, z-major), a cell's balls in their current order."""
    return np.argsort(cell_index_of(position, origin, cell_size, dims), kind="stable")


def permute_axis(array, axis: int, permutation: np.ndarray, ball_count: int) -> None:
    """Entries 0 .. ball_count - 1 of ``array`` along ``axis`` <- those at ``permutation``."""
    whole = array.to_numpy()
    index = [slice(None)] * whole.ndim
    index[axis] = slice(0, ball_count)
    whole[tuple(index)] = np.take(whole[tuple(index)], permutation, axis=axis)
    array.from_numpy(whole)


def permuted_slots(rows: dict, sv: np.ndarray, si: np.ndarray, permutation: np.ndarray, ball_count: int) -> dict:
    """The CSR contact list (ContactSlots' start, count, sv, si) with its balls moved by ``permutation``:
    each listed pair in the row of its lower new index, rows packed and sorted by partner, each pair's
    shear and rolling history and active flag kept (negated when its two balls swap roles), loads zero."""
    b = ball_count
    start, count = rows["start"].astype(np.int64), rows["count"][:b].astype(np.int64)
    listed = int(count.sum())
    first = np.repeat(start[:b], count)
    within = np.arange(listed) - np.repeat(np.cumsum(count) - count, count)
    slot = first + within
    new_index = np.empty(b, np.int64)
    new_index[permutation] = np.arange(b)
    owner = new_index[np.repeat(np.arange(b), count)]
    partner = si[slot, PARTNER].astype(np.int64)
    partner = np.where(partner < b, new_index[np.where(partner < b, partner, 0)], partner)
    swap = partner < owner  # only ball partners: pebbles and grips come after every ball
    low, high = np.minimum(owner, partner), np.maximum(owner, partner)
    sign = np.where(swap, -1.0, 1.0)[:, None]
    order = np.lexsort((high, low))
    new_sv = np.zeros_like(sv)
    new_si = np.zeros_like(si)
    new_sv[:listed, SHEAR] = (sv[slot, SHEAR] * sign)[order]
    new_sv[:listed, ROLL] = (sv[slot, ROLL] * sign)[order]
    new_si[:listed, PARTNER] = high[order]
    new_si[:listed, ACTIVE] = si[slot, ACTIVE][order]
    new_si[:listed, OWNER] = low[order]
    new_count = np.bincount(low, minlength=b).astype(rows["count"].dtype)
    new_start = np.zeros_like(rows["start"])
    new_start[1: b + 1] = np.cumsum(new_count)
    full_count = rows["count"].copy()
    full_count[:b] = new_count
    return {"start": new_start, "count": full_count, "sv": new_sv, "si": new_si}
