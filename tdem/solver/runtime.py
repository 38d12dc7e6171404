"""The one place Taichi is initialised .

`init` is idempotent for the same arch so that tests, the CLI and tools can all
call it; asking for a different arch after the first call is an error, because
Taichi invalidates every ndarray on re-initialisation.
"""

from __future__ import annotations

import atexit
import os

import taichi as ti

from tdem.errors import ArchError
from tdem.solver import laws
from tdem.config import ARCHES, PRECISIONS  # noqa: F401  (re-exported: the one list of each)

_active_arch: str | None = None
_active_precision: str | None = None


def init(arch: str = "cpu", *, precision: str = "f64", threads: int | None = None, profile: bool = False) -> str:
    """Initialise Taichi once; return the arch name in use.

    precision: "f64", or "mixed": the real type (Taichi's default_fp, tdem.solver.storage) is f32,
    positions stay f64. Like the arch, it is fixed for the process.
    threads: CPU worker threads (default: all cores).
    profile: turn on Taichi's kernel profiler (tools/bench.py --profile). The environment variable
    TDEM_KERNEL_PROFILE=1 turns it on for any command and prints its table when the process exits.
    """
    global _active_arch
    global _active_precision
    if arch not in ARCHES:
        raise ValueError(f"arch must be one of {ARCHES}, got {arch!r}")
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if _active_arch is not None:
        if arch != _active_arch:
            raise ArchError(f"Taichi is already initialised on {_active_arch!r} in this process and cannot switch "
                            f"to {arch!r}: run the {arch!r} case in another process")
        if precision != _active_precision:
            raise ArchError(f"Taichi is already initialised in {_active_precision!r} precision in this process "
                            f"and cannot switch to {precision!r}: run the {precision!r} case in another process")
        return _active_arch
    ti_arch = {"cpu": ti.cpu, "cuda": ti.cuda, "gpu": ti.gpu, "vulkan": ti.vulkan, "metal": ti.metal}[arch]
    # Positions are always f64 (tdem.solver.storage): DEM overlaps are ~1e-6 of positions.
    options = {"cpu_max_num_threads": threads} if threads else {}
    at_exit = os.environ.get("TDEM_KERNEL_PROFILE") == "1"
    if profile or at_exit:
        options["kernel_profiler"] = True
    real = ti.f32 if precision == "mixed" else ti.f64
    ti.init(arch=ti_arch, default_fp=real, default_ip=ti.i32, random_seed=0,
            log_level=ti.WARN, offline_cache=True, **options)
    laws.define_types()  # the law's structs in the real type
    _active_arch = arch
    _active_precision = precision
    if at_exit:
        atexit.register(ti.profiler.print_kernel_profiler_info, "count")
    return arch


def active_arch() -> str | None:
    """The arch passed to `init`, or None before it."""
    return _active_arch
