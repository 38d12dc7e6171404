"""The static model: what a run is made of, built once and then only read.

Particles are the balls (free spheres) followed by the pebbles of any clump
rings (kinematic spheres that belong to a ring body). Contact families are
rows of a small parameter table indexed by the constants below.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from . import laws
from .boundaries import RingGeometry
from .config import Config, ContactFamilyConfig

# Rows of Model.family_params.
BALL_BALL, BALL_FACET, BALL_PEBBLE = 0, 1, 2
FAMILY_NAMES = ("ball_ball", "ball_facet", "ball_pebble")


def family_row(family: ContactFamilyConfig) -> list[float]:
    """One row of the family table, in the column order of tdem.laws."""
    row = [0.0] * laws.FAMILY_PARAM_COUNT
    row[laws.EMOD] = family.emod
    row[laws.KRATIO] = family.kratio
    row[laws.FRIC] = family.fric
    row[laws.RR_FRIC] = family.rr_fric
    row[laws.DP_NRATIO] = family.dp_nratio
    row[laws.DP_SRATIO] = family.dp_sratio
    row[laws.DP_MODE] = float(family.dp_mode)
    return row


@dataclass
class Model:
    """Static data of a run. Host copies are numpy; device copies Taichi ndarrays.

    ball_count: number of free balls (indices 0..ball_count-1).
    radius: (P,) f64 [m] for all particles (balls then pebbles).
    mass: (P,) f64 [kg]; a pebble carries its ring's mass (the contact's inertial mass).
    inertia: (P,) f64 [kg m^2], 2/5 m r^2 for balls.
    body: (P,) i32, -1 for a ball, the ring index for a pebble.
    family_params: (3, 7) f64, rows BALL_BALL, BALL_FACET, BALL_PEBBLE.
    facet_names: names of the planes, in facet index order.
    facet_normal: (F, 3) f64 unit normals pointing into the domain.
    dt [s], gravity (3,) [m/s^2], local_damping [-], skin [m].
    rings: the clump-ring stack whose pebbles follow the balls, or None.
    """

    ball_count: int
    radius: np.ndarray
    mass: np.ndarray
    inertia: np.ndarray
    body: np.ndarray
    family_params: np.ndarray
    facet_names: tuple[str, ...]
    facet_normal: np.ndarray
    dt: float
    gravity: np.ndarray
    local_damping: float
    skin: float
    initial_slots: int
    rings: "RingGeometry | None" = None

    def __post_init__(self) -> None:
        if self.rings is not None:
            self.d_pebble_offset = _nd_vec3(self.rings.pebble_offset)
            self.d_ring_mass = _nd_f64(self.rings.mass)
        self.d_radius = _nd_f64(self.radius)
        self.d_mass = _nd_f64(self.mass)
        self.d_inertia = _nd_f64(self.inertia)
        self.d_body = ti.ndarray(ti.i32, shape=len(self.body))
        self.d_body.from_numpy(self.body.astype(np.int32))
        self.d_family_params = ti.ndarray(ti.f64, shape=self.family_params.shape)
        self.d_family_params.from_numpy(self.family_params)
        self.d_facet_normal = _nd_vec3(self.facet_normal)

    @property
    def particle_count(self) -> int:
        return len(self.radius)

    @property
    def facet_count(self) -> int:
        return len(self.facet_names)

    def facet_index(self, name: str) -> int:
        return self.facet_names.index(name)


def _nd_f64(values: np.ndarray) -> ti.Ndarray:
    arr = ti.ndarray(ti.f64, shape=max(len(values), 1))
    if len(values):
        padded = np.zeros(arr.shape, np.float64)
        padded[: len(values)] = values
        arr.from_numpy(padded)
    return arr


def _nd_vec3(values: np.ndarray) -> ti.Ndarray:
    arr = ti.Vector.ndarray(3, ti.f64, shape=max(len(values), 1))
    padded = np.zeros((arr.shape[0], 3), np.float64)
    padded[: len(values)] = np.asarray(values, np.float64).reshape(-1, 3)
    arr.from_numpy(padded)
    return arr


def sphere_mass(radius: np.ndarray, density: np.ndarray) -> np.ndarray:
    """Mass [kg] of spheres of radius [m] and density [kg/m^3]."""
    return 4.0 / 3.0 * math.pi * np.asarray(radius) ** 3 * np.asarray(density)


def default_skin(radius: np.ndarray) -> float:
    """0.2 x the smallest ball radius (0.18 mm for the paper's sand, cf. design.md)."""
    return 0.2 * float(np.min(radius))


def build_model(config: Config, ball_radius: np.ndarray, ball_density: np.ndarray, *,
                rings: RingGeometry | None = None, facet_names: tuple[str, ...] | None = None,
                facet_normal: np.ndarray | None = None) -> Model:
    """Build the static model for balls (and the pebbles of optional rings)."""
    ball_radius = np.asarray(ball_radius, np.float64)
    ball_mass = sphere_mass(ball_radius, ball_density)
    radius, mass, inertia, body = [ball_radius], [ball_mass], [0.4 * ball_mass * ball_radius**2], \
        [np.full(len(ball_radius), -1, np.int32)]
    if rings is not None and len(rings.pebble_ring):
        pebbles = len(rings.pebble_ring)
        radius.append(np.full(pebbles, rings.pebble_radius))
        mass.append(rings.mass[rings.pebble_ring])
        inertia.append(np.zeros(pebbles))
        body.append(rings.pebble_ring.astype(np.int32))
    contact = config.contact
    families = np.array([family_row(contact.ball_ball), family_row(contact.ball_facet),
                         family_row(contact.ball_pebble)], np.float64)
    if facet_names is None:
        facet_names = tuple(f.name for f in config.facets)
        facet_normal = np.array([f.normal for f in config.facets], np.float64)
    return Model(
        ball_count=len(ball_radius),
        radius=np.concatenate(radius),
        mass=np.concatenate(mass),
        inertia=np.concatenate(inertia),
        body=np.concatenate(body),
        family_params=families,
        facet_names=tuple(facet_names),
        facet_normal=np.asarray(facet_normal, np.float64).reshape(-1, 3),
        dt=config.simulation.dt,
        gravity=np.array(config.simulation.gravity, np.float64),
        local_damping=config.damping.local,
        skin=config.neighbors.skin or default_skin(ball_radius),
        initial_slots=config.neighbors.slots or 12,
        rings=rings,
    )


def critical_timestep(model: Model) -> float:
    """sqrt(m/k) of the smallest ball against its stiffest contact [s] (pfc_formulas.md section 4)."""
    r = model.radius[: model.ball_count]
    m = model.mass[: model.ball_count]
    emod = model.family_params[:, laws.EMOD].max()
    kn = math.pi * emod * r  # the ball-facet form, the stiffest for a given radius
    return float(np.min(np.sqrt(m / kn)))
