"""What a specimen's sizes must allow: enough balls of its grading in its mould, and a periodic cell
whose sides hold its largest balls (pure Python; tdem.config's checks call these)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from tdem.config import Config, SpecimenConfig

# A specimen has at least this many balls, and balls given by count fill at
# least this fraction of the mould (a loose random packing is ~0.55: fewer balls
# leave most of the mould empty and the test is no longer of a specimen).
MIN_BALLS = 20
MAX_BALLS = 20_000_000  # beyond any one machine's memory for the state and contact tables
MIN_SOLID_FRACTION = 0.25


def check_grading(spec: SpecimenConfig, problems: list[str]) -> None:
    """The sieve curve must be valid and the balls must fit the mould."""
    from tdem.config import grading  # pure numpy

    try:
        curve = grading.Grading(spec.grading.sieve_size, spec.grading.percent_passing, spec.grading.scale)
        mean_volume = grading.mean_particle_volume(curve)
    except (ValueError, ArithmeticError) as err:
        problems.append(f"specimen.grading: {err}")
        return
    mould = math.pi * (0.5 * spec.diameter) * (0.5 * spec.diameter) * spec.mould_height
    if not (mean_volume > 0 and math.isfinite(mean_volume) and math.isfinite(mould)):
        problems.append(f"specimen.grading: sieve sizes x scale {spec.grading.scale:g} give no finite ball size")
        return
    if spec.particle_count:
        solid_fraction = spec.particle_count * mean_volume / mould
        if solid_fraction > 0.64:  # random close packing
            problems.append(f"specimen.particle_count: {spec.particle_count} balls of this grading fill "
                            f"{solid_fraction:.2f} of the mould; at most 0.64 (close packing) can fit")
        elif solid_fraction < MIN_SOLID_FRACTION:
            needed = int(MIN_SOLID_FRACTION * mould / mean_volume) + 1
            problems.append(f"specimen.particle_count: {spec.particle_count} balls of this grading fill only "
                            f"{solid_fraction:.3f} of the mould, too few to fill it (at least "
                            f"{MIN_SOLID_FRACTION}: {needed} balls; 0 derives the count from the porosity)")
    derived = (1.0 - spec.porosity) * mould / mean_volume
    if not math.isfinite(derived):
        problems.append(f"specimen.grading: balls of scale {spec.grading.scale:g} are too small to count in the mould")
        return
    count = spec.particle_count or int(round(derived))
    if count > MAX_BALLS:
        problems.append(f"specimen: {count:.3g} balls of this grading would fill a {spec.diameter * 1e3:g} mm x "
                        f"{spec.mould_height * 1e3:g} mm mould; at most {MAX_BALLS:.0e}")
    elif count < MIN_BALLS:
        problems.append(f"specimen: {count} balls of this grading in a {spec.diameter * 1e3:g} mm x "
                        f"{spec.mould_height * 1e3:g} mm mould; a specimen needs at least {MIN_BALLS}")
    largest = spec.grading.scale * max(spec.grading.sieve_size)
    if spec.diameter < 2.0 * largest or spec.mould_height < largest:
        problems.append(f"specimen.diameter: a {spec.diameter * 1e3:g} mm x {spec.mould_height * 1e3:g} mm mould "
                        f"cannot hold balls up to {largest * 1e3:.3g} mm across (needs a diameter of at least "
                        "two and a height of at least one largest ball)")


# A periodic cell's side holds at least this many of its largest balls (diameter plus skin): the
# neighbour search's three cells a side (tdem.solver.periodic.MIN_CELLS), each at least the largest
# cutoff (the skin is 0.2 of the smallest radius: at most a tenth of the largest diameter).
CELL_SIDE_BALLS = 3.3


def check_cell(config: Config, problems: list[str]) -> None:
    """What a periodic cell cannot have: gravity, cap grips, driven rings, facets, sides under
    CELL_SIDE_BALLS largest balls."""
    spec = config.specimen
    if any(config.simulation.gravity):
        problems.append("simulation.gravity: a periodic cell has no floor to settle on; set [0, 0, 0]")
    if config.caps.kind != "flat":
        problems.append(f"caps.kind: a periodic cell has no caps ({config.caps.kind!r} given)")
    if config.ring.motion != "free":
        problems.append("ring.motion: a periodic cell has no rings to drive")
    if config.facets:
        problems.append("facets: a periodic cell has no walls")
    if spec.grading.sieve_size:
        largest = spec.grading.scale * max(spec.grading.sieve_size)
        width = cell_width(spec)
        for key, side in (("specimen.cell_width", width), ("specimen.mould_height", spec.mould_height)):
            if side < CELL_SIDE_BALLS * largest:
                problems.append(f"{key}: the cell's {side * 1e3:.3g} mm side must hold {CELL_SIDE_BALLS} of its "
                                f"largest balls ({largest * 1e3:.3g} mm): a ball would meet two images of another")


def cell_width(spec: SpecimenConfig) -> float:
    """The periodic cell's side in x and y [m] (specimen.cell_width, or the square of the cylinder's area)."""
    return spec.cell_width or math.sqrt(math.pi) * 0.5 * spec.diameter
