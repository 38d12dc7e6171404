"""Device storage: a few packed Taichi ndarrays instead of one array per quantity.

A direct kernel launch costs Taichi's Python-side handling of every
argument (about 10-20 us for each ndarray on this project's 2-core machine;
a vector-valued scalar argument more), so the solver packs related
quantities into one ndarray, passes control values through a small f64
array, and launches its step kernel through compute graphs
(tdem.simulation.StepGraphs), whose launches are made in C++. Particle
arrays are quantity-major (``pv[X, i]`` is particle i's position: the
positions of neighbouring particles, which the contact loop reads, sit
together); slot and contact arrays are slot-major (``sv[slot, FORCE]`` in the
CSR contact list, ``fv[i, f, ...]`` for ball-facet contacts: what the gather
reads of one slot, its force and torque, sits together). Kernels over
ndarrays compile once per process (and are kept by Taichi's offline cache
across processes) whatever the scene size, unlike kernels specialised on
fields, which recompile for every new set of fields.

``View`` gives host code one quantity of a packed array with the ndarray
interface it used before (``to_numpy``, ``from_numpy``, ``fill``, ``shape``).
"""

from __future__ import annotations

import numpy as np
import taichi as ti

vec3 = ti.math.vec3

# Leading index of State.pv (vec3, one row per particle quantity) and State.ps (f64).
X, V, W, REF, BALL_FORCE, BALL_TORQUE, NET_FORCE = range(7)
RADIUS, MASS, INERTIA = range(3)
# Control.values (f64): gravity x, y, z [m/s^2], rings free (1.0) or held (0.0).
GRAVITY, RINGS_FREE = 0, 3
V1 = ti.types.ndarray(dtype=vec3, ndim=1)
V2 = ti.types.ndarray(dtype=vec3, ndim=2)
V3 = ti.types.ndarray(dtype=vec3, ndim=3)
F1 = ti.types.ndarray(dtype=ti.f64, ndim=1)
F2 = ti.types.ndarray(dtype=ti.f64, ndim=2)
I1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
I2 = ti.types.ndarray(dtype=ti.i32, ndim=2)
I3 = ti.types.ndarray(dtype=ti.i32, ndim=3)


def vectors(*shape: int) -> ti.Ndarray:
    """A zeroed vec3 f64 ndarray (every extent at least 1)."""
    arr = ti.Vector.ndarray(3, ti.f64, shape=tuple(max(int(n), 1) for n in shape))
    arr.fill(0.0)
    return arr


def scalars(dtype, *shape: int) -> ti.Ndarray:
    """A zeroed scalar ndarray (every extent at least 1)."""
    arr = ti.ndarray(dtype, shape=tuple(max(int(n), 1) for n in shape))
    arr.fill(0)
    return arr


class View:
    """One quantity of a packed ndarray: ``array[row]`` (quantity-major arrays), the entries whose
    last index (before a vector's components) is ``column`` (slot-major arrays), ``array[:, cols]``,
    or the whole array."""

    def __init__(self, array: ti.Ndarray, column: int | None = None, cols: slice | int | None = None, *,
                 row: int | None = None):
        self.array = array
        self.row = row
        self.column = column
        self.cols = cols
        self._vector = isinstance(array, ti.lang.matrix.VectorNdarray)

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
        return np.ascontiguousarray(self.array.to_numpy()[self._index()])

    def from_numpy(self, values: np.ndarray) -> None:
        whole = self.array.to_numpy()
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
