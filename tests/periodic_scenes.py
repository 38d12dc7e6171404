"""Periodic cells built directly from arrays (tests of tdem.solver.periodic and its Vulkan twin)."""

import numpy as np

from tdem.solver import laws
from tdem.solver.model import Model
from tdem.solver.simulation import make_simulation

DENSITY = 2650.0


def family(emod=1.0e8, kratio=1.5, fric=0.5, rr_fric=0.1, dp_nratio=0.0, dp_sratio=0.0) -> list[float]:
    row = [0.0] * laws.FAMILY_PARAM_COUNT
    row[laws.EMOD], row[laws.KRATIO], row[laws.FRIC], row[laws.RR_FRIC] = emod, kratio, fric, rr_fric
    row[laws.DP_NRATIO], row[laws.DP_SRATIO] = dp_nratio, dp_sratio
    return row


def cell_sim(position, velocity, cell, *, radius=1.0e-3, spin=None, dt=1.0e-7, skin=2.0e-4, damping=0.0,
             params=None, wait_policy="passive"):
    """A Simulation of balls of ``radius`` (scalar or (N,)) in a periodic cell (Lx, Ly, Lz) [m]."""
    position = np.asarray(position, np.float64).reshape(-1, 3)
    n = len(position)
    r = np.broadcast_to(np.asarray(radius, np.float64), (n,)).copy()
    m = 4.0 / 3.0 * np.pi * r**3 * DENSITY
    table = np.array([params or family()] * 3)
    model = Model(ball_count=n, radius=r, mass=m, inertia=0.4 * m * r**2, family_params=table, facet_names=(),
                  facet_normal=np.zeros((0, 3)), dt=dt, gravity=np.zeros(3), local_damping=damping, skin=skin,
                  initial_slots=6, cell=cell, reorder=False, wait_policy=wait_policy)
    spin = np.zeros_like(position) if spin is None else np.asarray(spin, np.float64).reshape(-1, 3)
    return make_simulation(model, position, np.asarray(velocity, np.float64).reshape(-1, 3), spin,
                           np.zeros((0, 3)), np.zeros((0, 3)))


def set_edge(sim, sx=0.0, sy=0.0):
    """Give the cell a shear offset (its third edge (sx, sy, sz)) before the first step."""
    from tdem.solver import periodic

    cell = sim.state.cell.cell.to_numpy()
    cell[periodic.SX], cell[periodic.SY] = sx, sy
    cell[periodic.REF_EDGE], cell[periodic.REF_EDGE + 1] = sx, sy
    sim.state.cell.cell.from_numpy(cell)


def random_cloud(n, r_low, r_high, sides, rng, *, gap=1.05):
    """(positions (n, 3), radii (n,)) of non-overlapping balls in a periodic box (minimum image)."""
    sides = np.asarray(sides, np.float64)
    position, radius = [], []
    while len(position) < n:
        x = rng.uniform(0.0, 1.0, 3) * sides
        r = rng.uniform(r_low, r_high)
        ok = True
        for y, q in zip(position, radius):
            d = x - y
            d -= np.round(d / sides) * sides
            if np.linalg.norm(d) < gap * (r + q):
                ok = False
                break
        if ok:
            position.append(x)
            radius.append(r)
    return np.array(position), np.array(radius)
