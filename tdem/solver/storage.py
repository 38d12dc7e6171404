"""Device storage: a few packed Taichi ndarrays instead of one array per quantity.

A direct kernel launch costs Taichi's Python-side handling of every
argument (about 10-20 us for each ndarray on this project's 2-core machine;
a vector-valued scalar argument more), so the solver packs related
quantities into one ndarray, passes control values through a small f64
array, and launches its step kernel through compute graphs
(tdem.solver.simulation.StepGraphs), whose launches are made in C++. Particle
arrays are quantity-major (``px[X, i]`` is particle i's position: the
positions of neighbouring particles, which the contact loop reads, sit
together); slot and contact arrays are slot-major (``sv[slot, SHEAR]`` in the
CSR contact list, ``sl[entry, FORCE]`` for its loads, ``fv[i, f, ...]`` for
ball-facet contacts: what one contact reads and writes sits together). Kernels over
ndarrays compile once per process (and are kept by Taichi's offline cache
across processes) whatever the scene size, unlike kernels specialised on
fields, which recompile for every new set of fields.

``View`` gives host code one quantity of a packed array with the ndarray
interface it used before (``to_numpy``, ``from_numpy``, ``fill``, ``shape``).
A view of a quantity per ball shows the balls by their ids, in the order
the run was given them, whatever order they are kept in on the device
(``BallOrder``, tdem.solver.reorder).
"""

from __future__ import annotations

import numpy as np
import taichi as ti

# The run's real type is Taichi's default_fp (tdem.solver.runtime.init: f64, or f32 in mixed
# precision): ``vec3``, ``float`` annotations and float literals in kernels are of that type. Positions
# and the geometry they are measured against are always f64 (``pos3``): at 70 mm a ball moving
# 0.01 m/s moves 1e-8 m in a 1e-6 s step, about three f32 ulps of its position.
vec3 = ti.math.vec3
pos3 = ti.types.vector(3, ti.f64)

# Leading index of State.px (pos3), State.pv (vec3, one row per particle quantity) and State.ps (real).
X, REF = range(2)
V, W, BALL_FORCE, BALL_TORQUE, NET_FORCE = range(5)
RADIUS, MASS, INERTIA = range(3)
# Control.values (f64): gravity x, y, z [m/s^2], rings free (1.0) or held (0.0).
GRAVITY, RINGS_FREE = 0, 3
V1 = ti.types.ndarray(dtype=vec3, ndim=1)  # real vectors
V2 = ti.types.ndarray(dtype=vec3, ndim=2)
V3 = ti.types.ndarray(dtype=vec3, ndim=3)
P1 = ti.types.ndarray(dtype=pos3, ndim=1)  # f64 vectors: positions, geometry
P2 = ti.types.ndarray(dtype=pos3, ndim=2)
R1 = ti.types.ndarray(dtype=float, ndim=1)  # real scalars
R2 = ti.types.ndarray(dtype=float, ndim=2)
F1 = ti.types.ndarray(dtype=ti.f64, ndim=1)  # f64 scalars
F2 = ti.types.ndarray(dtype=ti.f64, ndim=2)
I1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
I2 = ti.types.ndarray(dtype=ti.i32, ndim=2)


def real():
    """The run's real type (ti.f64, or ti.f32 in mixed precision): Taichi's default_fp."""
    return ti.lang.impl.get_runtime().default_fp


def real_numpy() -> type:
    """The numpy type of the real type (what host arrays bound for real-typed ndarrays hold)."""
    return np.float32 if real() == ti.f32 else np.float64


def vectors(*shape: int) -> ti.Ndarray:
    """A zeroed vec3 ndarray of the real type (every extent at least 1)."""
    arr = ti.Vector.ndarray(3, real(), shape=tuple(max(int(n), 1) for n in shape))
    arr.fill(0.0)
    return arr


def vectors64(*shape: int) -> ti.Ndarray:
    """A zeroed vec3 f64 ndarray (positions and geometry; every extent at least 1)."""
    arr = ti.Vector.ndarray(3, ti.f64, shape=tuple(max(int(n), 1) for n in shape))
    arr.fill(0.0)
    return arr


def scalars(dtype, *shape: int) -> ti.Ndarray:
    """A zeroed scalar ndarray (every extent at least 1); ``float`` is the real type."""
    if dtype is float:
        dtype = real()
    arr = ti.ndarray(dtype, shape=tuple(max(int(n), 1) for n in shape))
    arr.fill(0)
    return arr


class BallOrder:
    """Where each ball is kept on the device: ``ids[d]`` is the id of the ball at device index d,
    or ``ids`` is None while they are kept in id order (tdem.solver.reorder moves them into cell order).
    Particles past the balls (ring pebbles, cap grips) never move."""

    def __init__(self, ball_count: int):
        self.ball_count = ball_count
        self.ids: np.ndarray | None = None

    def to_ids(self, values: np.ndarray) -> np.ndarray:
        """Device-ordered values (balls first along axis 0) -> the same in id order."""
        if self.ids is None:
            return values
        out = values.copy()
        out[self.ids] = values[: self.ball_count]
        return out

    def to_device(self, values: np.ndarray) -> np.ndarray:
        """Values in id order (balls first along axis 0) -> the same in device order."""
        if self.ids is None:
            return values
        out = np.array(values, copy=True)
        out[: self.ball_count] = np.asarray(values)[self.ids]
        return out

    def particle_ids(self, index: np.ndarray) -> np.ndarray:
        """Device particle indices -> particle ids (balls mapped, pebbles and grips as they are)."""
        if self.ids is None:
            return index
        index = np.asarray(index)
        is_ball = index < self.ball_count
        return np.where(is_ball, self.ids[np.where(is_ball, index, 0)], index)


class View:
    """One quantity of a packed ndarray: ``array[row]`` (quantity-major arrays), the entries whose
    last index (before a vector's components) is ``column`` (slot-major arrays), ``array[:, cols]``,
    or the whole array. With ``per_ball``, the view's first axis is the ball (or particle, balls
    first) and host code sees and writes it in id order (``order``, a BallOrder, set by the State)."""

    def __init__(self, array: ti.Ndarray, column: int | None = None, cols: slice | int | None = None, *,
                 row: int | None = None, per_ball: bool = False):
        self.array = array
        self.row = row
        self.column = column
        self.cols = cols
        self.per_ball = per_ball
        self.order: BallOrder | None = None
        self._vector = isinstance(array, ti.lang.matrix.VectorNdarray)

    def _ordered(self) -> BallOrder | None:
        """The order this view maps balls by, or None (not per ball, or the balls are in id order)."""
        return self.order if self.per_ball and self.order is not None and self.order.ids is not None else None

    def _index(self):
        if self.row is not None:
            return self.row
        if self.column is not None:
            return (Ellipsis, self.column, slice(None)) if self._vector else (Ellipsis, self.column)
        return Ellipsis if self.cols is None else (slice(None), self.cols)

    @property
    def shape(self) -> tuple[int, ...]:
        return np.empty(self.array.shape, np.int8)[self._index()].shape

    def to_numpy(self) -> np.ndarray:
        """A host copy; f32 values (mixed precision) as f64, exactly (from_numpy narrows them back)."""
        values = np.ascontiguousarray(self.array.to_numpy()[self._index()])
        if values.dtype == np.float32:
            values = values.astype(np.float64)
        order = self._ordered()
        return values if order is None else order.to_ids(values)

    def from_numpy(self, values: np.ndarray) -> None:
        whole = self.array.to_numpy()
        order = self._ordered()
        if order is not None:
            values = order.to_device(np.broadcast_to(values, whole[self._index()].shape))
        whole[self._index()] = values
        self.array.from_numpy(whole)

    def fill(self, value) -> None:
        whole = self.array.to_numpy()
        whole[self._index()] = value
        self.array.from_numpy(whole)


def load(target: ti.Ndarray, values: np.ndarray) -> None:
    """Copy ``values`` into the leading entries of ``target``; the rest is kept."""
    whole = target.to_numpy()
    values = np.asarray(values)
    if values.size:
        whole[tuple(slice(0, n) for n in values.shape)] = values
    target.from_numpy(whole)
