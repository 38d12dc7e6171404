"""The static model: what a run is made of, built once and then only read.

Particles are the balls (free spheres) followed by the pebbles of any clump
rings (kinematic spheres that belong to a ring body). Contact families are
rows of a small parameter table indexed by the constants below.
"""

from __future__ import annotations

import math
import numpy as np
import taichi as ti

from tdem.solver import laws, storage
from tdem.solver.boundaries import RingGeometry
from tdem.config import Config, ContactFamilyConfig, SimulationConfig

from tdem.solver.neighbors import INITIAL_SLOTS_PER_BALL
from tdem.solver.laws import BALL_BALL, BALL_FACET, BALL_PEBBLE, FAMILY_NAMES  # noqa: F401 - rows of family_params


def family_row(family: ContactFamilyConfig) -> list[float]:
    """One row of the family table, in the column order of tdem.solver.laws."""
    row = [0.0] * laws.FAMILY_PARAM_COUNT
    row[laws.EMOD] = family.emod
    row[laws.KRATIO] = family.kratio
    row[laws.FRIC] = family.fric
    row[laws.RR_FRIC] = family.rr_fric
    row[laws.DP_NRATIO] = family.dp_nratio
    row[laws.DP_SRATIO] = family.dp_sratio
    row[laws.DP_MODE] = float(family.dp_mode)
    return row


class Model:
    """Static data of a run, built once and then only read.

    ball_count: number of free balls (indices 0..ball_count-1).
    initial_radius, initial_mass, initial_inertia: (P,) f64 [m], [kg], [kg m^2] of all
    particles (balls then pebbles) at the start; a pebble carries its ring's mass
    (the contact's inertial mass). The current values live in the State (radius
    expansion grows them).
    Particles are recognised by index: balls below ball_count, then the ring pebbles, then the grips.
    grips: tdem.apparatus.grips.GripGeometry or None: glued balls or ridge pebbles, particles grip_start ..
    grip_start + grip_count - 1 (after the pebbles), met with the ball_facet family; grip_offset (G,)
    vec3 and grip_cap (G,) i32 on the device.
    family_params: (3, 7) f64 Table 1 rows BALL_BALL, BALL_FACET, BALL_PEBBLE (the
    Control holds the active table, which stages may change).
    laws: the tdem.solver.laws.LAWS entry of each family, chosen at compile time.
    facet_names; facet_normal: (F, 3) f64 unit normals pointing into the domain.
    dt [s], gravity (3,) [m/s^2], local_damping [-], skin [m].
    wait_policy: simulation.wait_policy ("spin": on the CPU the step's phases run by a team of workers,
    tdem.solver.step.team_kernel).
    rings: the ring stack, or None; pebble_offset (Q,) vec3 and ring_mass (R,) f64 on the device.
    cell: (Lx, Ly, Lz) [m] of a periodic cell (tdem.solver.periodic: balls only, no facets, rings or
    grips), or None.
    """

    def __init__(self, *, ball_count: int, radius: np.ndarray, mass: np.ndarray, inertia: np.ndarray,
                 family_params: np.ndarray, facet_names: tuple[str, ...],
                 facet_normal: np.ndarray, dt: float, gravity: np.ndarray, local_damping: float, skin: float,
                 initial_slots: int, rings: "RingGeometry | None" = None, grips=None,
                 law_names: tuple[str, str, str] = ("rrlinear",) * 3, reorder: bool = True,
                 cell: tuple[float, float, float] | None = None, wait_policy: str = SimulationConfig().wait_policy):
        self.ball_count = int(ball_count)
        self.initial_radius = np.asarray(radius, np.float64)
        self.initial_mass = np.asarray(mass, np.float64)
        self.initial_inertia = np.asarray(inertia, np.float64)
        self.family_params = np.asarray(family_params, np.float64)
        self.facet_names = tuple(facet_names)
        self.facet_normal = np.asarray(facet_normal, np.float64).reshape(-1, 3)
        self.dt = float(dt)
        self.gravity = np.asarray(gravity, np.float64)
        self.local_damping = float(local_damping)
        self.skin = float(skin)
        self.initial_slots = int(initial_slots)
        self.reorder = bool(reorder)  # tdem.solver.reorder may move the balls into cell order
        self.wait_policy = wait_policy  # "spin": the step's phases by a team of CPU workers (tdem.solver.step)
        self.rings = rings
        self.cell = None if cell is None else tuple(float(c) for c in cell)
        if self.cell is not None and (rings is not None or grips is not None or len(self.facet_names)):
            raise ValueError("a periodic cell holds balls only: no facets, rings or cap grips")
        self.law_names = tuple(law_names)
        self.law_key = ",".join(self.law_names)  # the step kernel's template argument (tdem.solver.laws.family_laws)
        laws.family_laws(self.law_key)  # every name is registered
        self.pebble_count = len(rings.pebble_ring) if rings is not None else 0
        self.ring_count = rings.count if rings is not None else 0
        self.pebbles_per_ring = self.pebble_count // self.ring_count if self.ring_count else 0
        self.pebble_offset = storage.vectors64(self.pebble_count)
        self.ring_mass = storage.scalars(float, self.ring_count)
        if rings is not None:
            storage.load(self.pebble_offset, rings.pebble_offset)
            storage.load(self.ring_mass, rings.mass)
        # Cap grips (tdem.apparatus.grips) follow the ring pebbles.
        self.grips = grips
        self.grip_start = self.ball_count + self.pebble_count
        self.grip_count = grips.count if grips is not None else 0
        self.grip_offset = storage.vectors64(self.grip_count)
        self.grip_cap = storage.scalars(ti.i32, self.grip_count)
        if grips is not None:
            storage.load(self.grip_offset, grips.offset)
            storage.load(self.grip_cap, grips.cap)

    def step_arguments(self) -> dict:
        """The model's part of the step kernel's arguments, by the kernel's parameter names."""
        rings = self.rings
        return {"pebble_offset": self.pebble_offset, "ring_mass": self.ring_mass, "grip_offset": self.grip_offset,
                "grip_cap": self.grip_cap, "ball_count": self.ball_count, "facet_count": self.facet_count,
                "ring_count": self.ring_count, "pebbles_per_ring": self.pebbles_per_ring,
                "grip_start": self.grip_start, "grip_count": self.grip_count,
                "ring_height": rings.height if rings else 1.0, "ring_radius": rings.inner_radius if rings else 0.0,
                "alpha": self.local_damping, "dt": self.dt}

    @property
    def periodic(self) -> bool:
        return self.cell is not None

    @property
    def particle_count(self) -> int:
        return len(self.initial_radius)

    @property
    def facet_count(self) -> int:
        return len(self.facet_names)


def sphere_mass(radius: np.ndarray, density: np.ndarray) -> np.ndarray:
    """Mass [kg] of spheres of radius [m] and density [kg/m^3]."""
    return 4.0 / 3.0 * math.pi * np.asarray(radius) ** 3 * np.asarray(density)


def default_skin(radius: np.ndarray) -> float:
    """0.2 x the smallest ball radius (0.14 mm for the paper's smallest balls, 0.70 mm)."""
    return 0.2 * float(np.min(radius))


# A cap grip's mass: the cap is kinematic, so a contact's inertial mass m1 m2 / (m1 + m2) is the ball's.
GRIP_MASS = 1.0e20


def build_model(config: Config, ball_radius: np.ndarray, ball_density: np.ndarray, *,
                rings: RingGeometry | None = None, facet_names: tuple[str, ...] | None = None,
                facet_normal: np.ndarray | None = None, grips=None, cell=None) -> Model:
    """Build the static model for balls (and the pebbles of optional rings)."""
    ball_radius = np.asarray(ball_radius, np.float64)
    ball_mass = sphere_mass(ball_radius, ball_density)
    radius, mass, inertia = [ball_radius], [ball_mass], [0.4 * ball_mass * ball_radius**2]
    if rings is not None and len(rings.pebble_ring):
        pebbles = len(rings.pebble_ring)
        radius.append(np.full(pebbles, rings.pebble_radius))
        mass.append(rings.mass[rings.pebble_ring])
        inertia.append(np.zeros(pebbles))
    if grips is not None:
        radius.append(grips.radius)
        mass.append(np.full(grips.count, GRIP_MASS))
        inertia.append(np.zeros(grips.count))
    contact = config.contact
    families = np.array([family_row(contact.ball_ball), family_row(contact.ball_facet),
                         family_row(contact.ball_pebble)], np.float64)
    if facet_names is None:
        facet_names = tuple(f.name for f in config.facets)
        facet_normal = np.array([f.normal for f in config.facets], np.float64)
    return Model(
        law_names=tuple(getattr(contact, name).model for name in FAMILY_NAMES),
        ball_count=len(ball_radius),
        radius=np.concatenate(radius),
        mass=np.concatenate(mass),
        inertia=np.concatenate(inertia),
        family_params=families,
        facet_names=tuple(facet_names),
        facet_normal=np.asarray(facet_normal, np.float64).reshape(-1, 3),
        dt=config.simulation.dt,
        gravity=np.array(config.simulation.gravity, np.float64),
        local_damping=config.damping.local,
        skin=config.neighbors.skin or default_skin(ball_radius),
        initial_slots=config.neighbors.slots or INITIAL_SLOTS_PER_BALL,
        reorder=config.neighbors.reorder,
        rings=rings,
        grips=grips,
        cell=cell,
        wait_policy=config.simulation.wait_policy,
    )


def critical_timestep(model: Model, scale: float = 1.0) -> float:
    """sqrt(m/k) of the smallest ball on the stiffest contact it can form [s], at ``1/scale`` times
    its initial radius (a specimen starts at a reduced radius: pass its initial scale).

    Only the families the run can form count, each with the normal stiffness its own law gives
    (Law.normal_stiffness; rrlinear, model.md Formulas 4: kn = pi E r_min^2 / L): ball-ball between
    two of the smallest balls, ball-facet when there are planes, ball-pebble when there are rings
    (a pebble of its radius, or a smooth ring's face). For rrlinear sqrt(m/k) grows with the
    radius (m ~ r^3, k ~ r).
    """
    b = model.ball_count
    smallest = int(np.argmin(model.initial_radius[:b]))
    r = float(model.initial_radius[smallest]) / scale
    mass = float(model.initial_mass[smallest]) / scale**3

    def stiffness_of(family: int, other_radius: float) -> float:
        law = laws.LAWS[model.law_names[family]]
        return law.normal_stiffness(model.family_params[family], other_radius, r)

    stiffness = [stiffness_of(BALL_BALL, r)] if b > 1 else []
    if model.facet_count:
        stiffness.append(stiffness_of(BALL_FACET, -1.0))
    if model.rings is not None:
        stiffness.append(stiffness_of(BALL_PEBBLE, -1.0 if model.rings.smooth else float(model.rings.pebble_radius)))
    return math.sqrt(mass / max(stiffness)) if stiffness else math.inf
