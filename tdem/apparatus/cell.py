"""The periodic cell: the ideal simple shear element, with no caps and no rings.

The same grading, porosity, contact law and stages as the apparatus's specimen,
in a box periodic along all three axes (tdem.solver.periodic): a side
``specimen.cell_width`` in x and y (by default the square of the cylinder's
cross-section, so the same mould volume and ball count) and the mould height.
The stages drive it through the same four calls they make on the apparatus,
read as the cell's velocity gradient:

- the top cap's z velocity v is the height's rate: dvz/dz = v / sz;
- the bottom cap's velocity u in x-y is the bottom images' velocity relative to
  the top ones: dvx/dz, dvy/dz = -u / sz (the apparatus's shear sense);
- the caps' points are the cell's: the bottom (-sx, -sy, 0), the top (0, 0, sz),
  s the third edge, so the shear strain is the offset over the height;
- the vertical stress is the cell's sigma_zz, the Love-Weber average
  (1/V) sum f (x) d over the contacts (compression positive, V = Lx Ly sz), and the
  servo's stiffness is A dsigma_zz/dsz for an affine compression, sum kn (n_z d_z)^2 / sz^2.

There is no gravity in a periodic cell (it has no floor); the settle stage
there only lets the packing come to rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tdem.apparatus import placement
from tdem.apparatus.specimen import ball_count_radii
from tdem.config import Config
from tdem.config.sizes import cell_width
from tdem.solver.model import build_model, default_skin
from tdem.solver.periodic import LX, LY, SX, SY, SZ
from tdem.solver.simulation import Simulation, make_simulation


@dataclass(frozen=True)
class Cell:
    """What the stages and measurements need of a periodic cell.

    width [m]: Lx = Ly; area [m^2] = width^2; mould_height [m]: the height it starts at;
    target_radius: (N,) f64 final ball radii [m]; initial_scale: the radius factor the balls start at.
    radius [m]: half the width (where the apparatus's figures and viewers take a specimen radius).
    """

    width: float
    area: float
    mould_height: float
    target_radius: np.ndarray
    initial_scale: float

    periodic = True
    rings = None

    @property
    def radius(self) -> float:
        return 0.5 * self.width

    def vertical(self, sim: Simulation) -> tuple[float, float, float]:
        """(sigma_zz [Pa], height sz [m], the servo's stiffness [N/m]) now (module docstring)."""
        sums, stiffness = sim.cell_sums()
        edges = sim.state.cell.edges()
        height = float(edges[SZ])
        volume = float(edges[LX] * edges[LY]) * height
        return float(sums[2, 2] / volume), height, float(stiffness / height**2)

    def set_top_velocity(self, sim: Simulation, velocity: float) -> None:
        gradient = sim.control.gradient
        gradient[2] = velocity / sim.state.cell.edges()[SZ]
        sim.control.gradient = gradient

    def set_bottom_velocity(self, sim: Simulation, velocity: np.ndarray) -> None:
        gradient = sim.control.gradient
        gradient[:2] = -np.asarray(velocity, np.float64)[:2] / sim.state.cell.edges()[SZ]
        sim.control.gradient = gradient

    def cap_points(self, sim: Simulation) -> np.ndarray:
        """(2, 3) the bottom's and the top's points [m] (module docstring)."""
        return cap_points(sim.state.cell.edges())

    def bottom_point(self, sim: Simulation) -> np.ndarray:
        return self.cap_points(sim)[0]


def cap_points(edges: np.ndarray) -> np.ndarray:
    """(2, 3) the cell's bottom (-sx, -sy, 0) and top (0, 0, sz) for its edges (Lx, Ly, sx, sy, sz) [m]."""
    return np.array([[-edges[SX], -edges[SY], 0.0], [0.0, 0.0, edges[SZ]]])


def build_cell(config: Config) -> tuple[Simulation, Cell]:
    """Simulation of a periodic cell at its initial (reduced-radius) placement."""
    spec = config.specimen
    rng = np.random.default_rng(config.simulation.seed)
    width = cell_width(spec)
    box = placement.Box((0.0, 0.0, 0.0), (width, width, spec.mould_height))
    target_radius = ball_count_radii(config, rng, box.volume)
    scale = placement.initial_scale(target_radius, box)
    position = placement.place_on_lattice(target_radius, box, scale, rng)
    model = build_model(config, target_radius * scale, np.full(len(target_radius), spec.density),
                        facet_names=(), facet_normal=np.zeros((0, 3)), cell=(width, width, spec.mould_height))
    model.skin = config.neighbors.skin or default_skin(target_radius)  # from the final radii
    cutoff = 2.0 * float(target_radius.max()) + model.skin
    if min(width, spec.mould_height) < 3.0 * cutoff:
        raise ValueError(f"the periodic cell ({width * 1e3:.3g} mm wide, {spec.mould_height * 1e3:.3g} mm high) needs "
                         f"sides of three times its largest cutoff, {3e3 * cutoff:.3g} mm")
    zeros = np.zeros_like(position)
    sim = make_simulation(model, position, zeros, zeros, np.zeros((0, 3)), np.zeros((0, 3)))
    return sim, Cell(width=width, area=width * width, mould_height=spec.mould_height, target_radius=target_radius,
                     initial_scale=scale)

