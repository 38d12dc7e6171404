"""Kernel launches made in C++: Taichi compute graphs built from a kernel's own annotations.

A direct launch of a Taichi kernel spends Taichi's Python-side handling of
every argument (type checks, shape extraction, setting it): about 10-20 us
for each ndarray on this project's 2-core development machine, so a launch
of the step kernel's ~35 arguments cost more than the device time of a
2,000-ball step. A compute graph takes the same arguments by name and makes
its launches in C++ (about 15-20 us for a small kernel). ``launcher`` turns a
kernel into a callable with the kernel's own positional arguments that runs
it ``repeats`` times through one graph; the graph's symbolic arguments come
from the kernel's annotations, so the two cannot drift apart. Graphs take
ndarrays and scalars only: a kernel launched this way has no
``ti.template()`` parameters (compile-time choices are closed over instead).

Reading and writing a few values is also cheaper element by element
(``read``, ``read_vector``: about 12-15 us an element) than through ``to_numpy``/``from_numpy``,
each a kernel launched from Python.
"""

import inspect

import numpy as np
import taichi as ti

from tdem.solver.storage import real


class Launcher:
    """``kernel`` dispatched ``repeats`` times in one compute graph; call it with the kernel's arguments."""

    def __init__(self, kernel, repeats: int = 1):
        parameters = inspect.signature(kernel).parameters
        self.names = tuple(parameters)
        symbols = []
        for name, parameter in parameters.items():
            kind = parameter.annotation
            if isinstance(kind, ti.types.ndarray_type.NdarrayType):
                dtype = real() if kind.dtype is float else kind.dtype
                symbols.append(ti.graph.Arg(ti.graph.ArgKind.NDARRAY, name, dtype=dtype, ndim=kind.ndim))
            elif kind in (ti.i32, ti.f64, ti.f32, ti.i64):
                symbols.append(ti.graph.Arg(ti.graph.ArgKind.SCALAR, name, dtype=kind))
            else:
                raise TypeError(f"{kernel.__name__}: argument {name!r} ({kind}) cannot be a graph argument")
        builder = ti.graph.GraphBuilder()
        for _ in range(repeats):
            builder.dispatch(kernel, *symbols)
        self.graph = builder.compile()
        self.repeats = repeats

    def __call__(self, *args) -> None:
        self.graph.run(dict(zip(self.names, args)))

    def run(self, arguments: dict) -> None:
        """Run with the kernel's arguments by name (``check_arguments`` them once first)."""
        self.graph.run(arguments)


def check_arguments(kernel, arguments: dict) -> None:
    """TypeError unless ``arguments`` names exactly ``kernel``'s parameters (a graph run does not say
    which one is missing or unknown)."""
    names = set(inspect.signature(kernel).parameters)
    missing, unknown = names - set(arguments), set(arguments) - names
    if missing or unknown:
        raise TypeError(f"{kernel.__name__} arguments: missing {sorted(missing)}, unknown {sorted(unknown)}")


_LAUNCHERS: dict = {}


def launcher(kernel, repeats: int = 1) -> Launcher:
    """The (cached) Launcher of ``kernel`` x ``repeats``; built once per process and Taichi runtime."""
    key = (kernel, repeats)
    if key not in _LAUNCHERS:
        _LAUNCHERS[key] = Launcher(kernel, repeats)
    return _LAUNCHERS[key]


def read(array, *index) -> float:
    """One element of a scalar ndarray (no kernel launch)."""
    return float(array[index])


def read_vector(array, *index):
    """One vec3 element of a vector ndarray as a numpy (3,) array (no kernel launch)."""
    return np.array(array[index].to_numpy(), np.float64)


# No `from __future__ import annotations` in this module: Taichi reads kernel annotations as objects.
@ti.kernel
def set_vector(array: ti.types.ndarray(dtype=ti.types.vector(3, ti.f64), ndim=1), index: ti.i32, x: ti.f64,
               y: ti.f64, z: ti.f64):
    """array[index] = (x, y, z) (the Control's per-facet f64 vectors; launch it through ``launcher``)."""
    for _ in range(1):
        array[index] = ti.types.vector(3, ti.f64)(x, y, z)
