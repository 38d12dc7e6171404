"""Build the VDDCSS specimen: sand radii from the grading, ring stack, caps.

The mould is the ring stack (inner radius = specimen radius) between two
caps, cap_bottom at z = 0 and cap_top at the mould height, facing inwards.
Balls are put on a jittered lattice at a reduced radius (tdem.apparatus.placement); the
generate stage expands them to the target porosity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tdem.apparatus import placement, grips
from tdem.config import grading
from tdem.solver.boundaries import RingGeometry, ring_stack
from tdem.config import Config
from tdem.solver.model import build_model, default_skin
from tdem.solver.simulation import Simulation, make_simulation

CAP_BOTTOM, CAP_TOP = 0, 1
CAP_NAMES = ("cap_bottom", "cap_top")


@dataclass(frozen=True)
class Specimen:
    """Geometry the stages and measurements need.

    radius [m]: specimen radius (ring inner face); area [m^2] = pi radius^2;
    mould_height [m]; target_radius: (N,) f64 final ball radii [m];
    initial_scale: radius factor the balls start at; rings: the ring stack.
    """

    radius: float
    area: float
    mould_height: float
    target_radius: np.ndarray
    initial_scale: float
    rings: RingGeometry

    periodic = False  # tdem.apparatus.cell.Cell is the periodic cell, which the stages drive through the same calls

    def vertical(self, sim: Simulation) -> tuple[float, float, float]:
        """(vertical stress on the top cap [Pa], height between the caps [m], summed top-cap contact
        stiffness [N/m]) now."""
        load, stiffness, height = sim.cap_state(CAP_TOP, CAP_BOTTOM)
        return float(load / self.area), float(height), float(stiffness)

    def set_top_velocity(self, sim: Simulation, velocity: float) -> None:
        """The top cap's z velocity [m/s] from the next step."""
        sim.control.set_facet_velocity(CAP_TOP, np.array([0.0, 0.0, velocity]))

    def set_bottom_velocity(self, sim: Simulation, velocity: np.ndarray) -> None:
        """The bottom cap's velocity (3,) [m/s] from the next step."""
        sim.control.set_facet_velocity(CAP_BOTTOM, velocity)

    def cap_points(self, sim: Simulation) -> np.ndarray:
        """(2, 3) the bottom and top caps' points now [m]."""
        return sim.state.facet_point.to_numpy()[[CAP_BOTTOM, CAP_TOP]]

    def bottom_point(self, sim: Simulation) -> np.ndarray:
        """(3,) the bottom cap's point now [m] (one element read)."""
        return sim.facet_point(CAP_BOTTOM)


def ball_radii(config: Config, rng: np.random.Generator, grip_volume: float = 0.0) -> np.ndarray:
    """Radii [m] sampled from the grading; the count fills the mould at the target porosity (the
    solid volume of any cap grips, ``grip_volume`` [m^3], counted as part of the fill)."""
    spec = config.specimen
    mould = placement.Cylinder(0.5 * spec.diameter, 0.0, spec.mould_height)
    return ball_count_radii(config, rng, mould.volume, grip_volume)


def ball_count_radii(config: Config, rng: np.random.Generator, volume: float, grip_volume: float = 0.0) -> np.ndarray:
    """Radii [m] sampled from the grading, as many as fill ``volume`` [m^3] at the target porosity
    (less any grips' solid volume), or specimen.particle_count."""
    spec = config.specimen
    g = grading.Grading(spec.grading.sieve_size, spec.grading.percent_passing, spec.grading.scale)
    solid = max((1.0 - spec.porosity) * volume - grip_volume, 0.0)
    count = spec.particle_count or int(round(grading.count_for_volume(g, solid)))
    return grading.sample_radii(g, count, rng)


def cap_grips(config: Config, radius: float, *, rng_seed: int):
    """The glued balls or ridge pebbles of both caps ([caps]), or None for flat caps.

    Glued balls come from their own random stream (seeded from the run's seed), so that the
    balls of the specimen are the same whatever the cap kind.
    """
    caps = config.caps
    if caps.kind == "flat":
        return None
    spec = config.specimen
    g = grading.Grading(spec.grading.sieve_size, spec.grading.percent_passing, spec.grading.scale)
    rng = np.random.default_rng([rng_seed, 8])
    try:
        return grips.cap_grips(caps.kind, face_radius=radius, caps=((CAP_BOTTOM, 1.0), (CAP_TOP, -1.0)),
                               facet_count=2 + len(config.facets), coverage=caps.coverage,
                               ridge_height=caps.ridge_height, ridge_spacing=caps.ridge_spacing,
                               sample_radii=lambda n: grading.sample_radii(g, n, rng), rng=rng)
    except ValueError as err:
        raise ValueError(f"caps: {err}") from None


def build_specimen(config: Config) -> tuple[Simulation, Specimen]:
    """Simulation of the specimen at its initial (reduced-radius) placement."""
    spec, ring_cfg = config.specimen, config.ring
    rng = np.random.default_rng(config.simulation.seed)
    radius = 0.5 * spec.diameter
    grip = cap_grips(config, radius, rng_seed=config.simulation.seed)
    target_radius = ball_radii(config, rng, grip.solid_volume if grip is not None else 0.0)
    # Keep the balls a pebble-free margin away from the ring face and caps (and their grips).
    margin = 0.02 * float(target_radius.min())
    low, high = (grip.thickness[CAP_BOTTOM], grip.thickness[CAP_TOP]) if grip is not None else (0.0, 0.0)
    # Glued caps' planes stand in front of their grips while the balls grow
    # (stages.hold_planes_before_grips): the top cap starts higher by both grip layers, so that the
    # balls grow in the mould's own height between the held planes; the rings cover as much more.
    held = low + high if grip is not None and grip.held_while_expanding else 0.0
    top = spec.mould_height + held
    rings = ring_stack(radius, spec.ring_cover * spec.mould_height + held, height=ring_cfg.height,
                       thickness=ring_cfg.thickness, density=ring_cfg.density, pebble_radius=ring_cfg.pebble_radius,
                       pebble_spacing=ring_cfg.pebble_spacing, smooth=ring_cfg.kind == "smooth")
    mould = placement.Cylinder(radius - margin, margin + low, top - margin - high)
    scale = placement.initial_scale(target_radius, mould)
    position = placement.place_on_lattice(target_radius, mould, scale, rng)

    facet_normal = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    names = CAP_NAMES + tuple(f.name for f in config.facets)
    normals = np.vstack([facet_normal, np.array([f.normal for f in config.facets]).reshape(-1, 3)])
    model = build_model(config, target_radius * scale, np.full(len(target_radius), spec.density), rings=rings,
                        facet_names=names, facet_normal=normals, grips=grip)
    # Skin from the final radii: the reduced start radii would make it needlessly small.
    model.skin = config.neighbors.skin or default_skin(target_radius)
    pebbles = np.zeros((len(rings.pebble_ring), 3))
    pebbles[:] = rings.pebble_offset
    pebbles[:, 2] += rings.z_center[rings.pebble_ring]
    points = np.vstack([[[0.0, 0.0, 0.0], [0.0, 0.0, top]],
                        np.array([f.point for f in config.facets]).reshape(-1, 3)])
    grip_position = points[grip.cap] + grip.offset if grip is not None else np.zeros((0, 3))
    all_position = np.vstack([position, pebbles, grip_position])
    zeros = np.zeros_like(all_position)
    velocities = np.vstack([np.zeros((2, 3)), np.array([f.velocity for f in config.facets]).reshape(-1, 3)])
    sim = make_simulation(model, all_position, zeros, zeros, points, velocities, rings_free=False)
    return sim, Specimen(radius=radius, area=math.pi * radius**2, mould_height=spec.mould_height,
                         target_radius=target_radius, initial_scale=scale, rings=rings)
