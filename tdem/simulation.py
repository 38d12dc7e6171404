"""The time stepper: neighbours (when the skin is used up) -> contacts -> integrate.

Two kernel launches a step (three with rings) and no host round-trip: the rebuild check reads
the device's displacement record only every few steps, as many as the fastest
particle allows (it may use at most a quarter of the remaining half-skin a step
at twice its last speed), never more than MAX_CHECK_INTERVAL.
"""

from __future__ import annotations

import math

import numpy as np
import taichi as ti

from . import boundaries, contacts, integrate, neighbors
from .config import Config
from .model import BALL_PEBBLE, Model, build_model
from .state import Control, State

MAX_CHECK_INTERVAL = 20


class Simulation:
    """Advances a State under a Model and a Control."""

    def __init__(self, model: Model, state: State, control: Control):
        self.model = model
        self.state = state
        self.control = control
        self.search = neighbors.NeighborSearch(model.particle_count, float(model.radius.max()), model.skin)
        self._facet_load = ti.Vector.ndarray(3, ti.f64, shape=max(model.facet_count, 1))

    @property
    def time(self) -> float:
        """Simulated time [s]."""
        return self.state.step * self.model.dt

    def rebuild(self) -> None:
        """Rebuild the neighbour list now, carrying contact history across."""
        s, m = self.state, self.model
        s.slots, s.reverse = self.search.rebuild(s.position, m.d_radius, m.ball_count, s.slots, s.reverse)
        integrate.copy_vec3(s.position, s.reference_position, m.particle_count)
        s.needs_rebuild = False

    def _check_neighbors(self) -> None:
        s, m = self.state, self.model
        displacement, speed = s.motion.to_numpy()
        if not (math.isfinite(displacement) and math.isfinite(speed)):
            raise FloatingPointError("particle positions or velocities are not finite")
        if s.needs_rebuild or displacement > 0.5 * m.skin:
            self.rebuild()
            # The speed record is empty until a step has run: check again after
            # one step rather than trusting it (it would read as "nothing moves").
            s.steps_to_check = 1
        else:
            margin = 0.5 * m.skin - displacement
            per_step = 2.0 * speed * m.dt
            steps = MAX_CHECK_INTERVAL if per_step <= 0.0 else int(0.25 * margin / per_step)
            s.steps_to_check = max(1, min(MAX_CHECK_INTERVAL, steps))
        s.motion.fill(0.0)

    def step(self, count: int = 1) -> None:
        """Advance ``count`` steps."""
        s = self.state
        for _ in range(count):
            if s.steps_to_check <= 0 or s.needs_rebuild:
                self._check_neighbors()
            self.launch_contacts()
            self.launch_integration()
            s.steps_to_check -= 1
            s.step += 1

    # Thin launchers: unpack model, state and control into each kernel's arguments.

    def launch_contacts(self) -> None:
        """Ball-ball, ball-pebble, ball-facet (and smooth-ring) loads of this step."""
        s, m, c = self.state, self.model, self.control
        slots = s.slots
        contacts.compute_contacts(
            s.position, s.velocity, s.spin, m.d_radius, m.d_mass, m.d_body, m.d_family_params,
            m.ball_count, slots.count, slots.partner, slots.shear, slots.roll, slots.active,
            slots.force, slots.torque, m.facet_count, s.facet_point, m.d_facet_normal,
            c.d_facet_velocity, s.facet_shear, s.facet_roll, s.facet_active, s.facet_force,
            s.ball_force, s.ball_torque, m.dt)
        if m.rings is not None and m.rings.smooth:  # adds the ring faces' loads before the gather
            boundaries.smooth_ring_step(
                s.position, s.velocity, s.spin, m.d_radius, m.d_mass, m.d_family_params, BALL_PEBBLE,
                m.ball_count, m.rings.count, m.rings.height, m.rings.inner_radius, s.ring_position,
                s.ring_velocity, m.d_ring_mass, s.ring_force, s.ring_contact, s.ring_shear, s.ring_roll,
                s.ring_active, s.ring_contact_force, s.ball_force, s.ball_torque, s.ring_block_force,
                int(c.rings_free), m.local_damping, m.dt)

    def launch_integration(self) -> None:
        """Gather loads per ball, integrate balls and facets, then move pebble rings."""
        s, m, c = self.state, self.model, self.control
        slots = s.slots
        integrate.gather_and_integrate(
            s.position, s.velocity, s.spin, m.d_mass, m.d_inertia, m.ball_count, s.ball_force,
            s.ball_torque, slots.force, slots.torque, s.reverse.count, s.reverse.slot,
            c.gravity, m.local_damping, m.dt, s.net_force, s.reference_position, s.motion,
            m.facet_count, s.facet_point, c.d_facet_velocity)
        if m.rings is not None and not m.rings.smooth:
            boundaries.advance_rings(
                s.position, s.velocity, slots.force, s.reverse.count, s.reverse.slot, m.ball_count,
                m.rings.count, len(m.rings.pebble_ring) // m.rings.count, m.d_pebble_offset,
                s.ring_position, s.ring_velocity, m.d_ring_mass, s.ring_force, int(c.rings_free),
                m.local_damping, m.dt, s.reference_position, s.motion)

    def scale_ball_radii(self, factor: float) -> None:
        """Grow (or shrink) every ball by ``factor`` and zero velocities (radius expansion)."""
        m, s = self.model, self.state
        integrate.scale_radii_and_calm(m.d_radius, m.d_mass, m.d_inertia, m.ball_count, factor,
                                       s.velocity, s.spin)
        p = m.particle_count
        m.radius, m.mass, m.inertia = (a.to_numpy()[:p] for a in (m.d_radius, m.d_mass, m.d_inertia))
        self.search.min_cell = 2.0 * float(m.radius.max()) + m.skin
        s.needs_rebuild = True

    def set_friction(self, family_params: np.ndarray) -> None:
        """Replace the contact-family table (e.g. frictionless radius expansion), (3, 7) f64."""
        self.model.family_params = np.array(family_params, np.float64)
        self.model.d_family_params.from_numpy(self.model.family_params)

    def unbalanced_force_ratio(self) -> float:
        """Mean |unbalanced force| over mean |contact force| (PFC mech.ratio.avg analogue) [-]."""
        b = self.model.ball_count
        net = np.linalg.norm(self.state.net_force.to_numpy()[:b], axis=1).mean()
        slots = self.state.slots
        active = slots.active.to_numpy()[:b] == 1
        forces = [np.linalg.norm(slots.force.to_numpy()[:b][active], axis=1)]
        facet_active = self.state.facet_active.to_numpy()[:b] == 1
        forces.append(np.linalg.norm(self.state.facet_force.to_numpy()[:b][facet_active], axis=1))
        all_forces = np.concatenate(forces)
        return float(net / all_forces.mean()) if all_forces.size and all_forces.mean() > 0 else math.inf

    def contact_count(self) -> int:
        """Active ball-ball and ball-pebble contacts."""
        return int((self.state.slots.active.to_numpy()[: self.model.ball_count] == 1).sum())

    def facet_loads(self) -> np.ndarray:
        """(F, 3) f64 force the balls exert on each facet [N], from the last step."""
        m = self.model
        contacts.facet_loads(self.state.facet_force, m.ball_count, m.facet_count, self._facet_load)
        return self._facet_load.to_numpy()[: m.facet_count]

    def restore(self, arrays: dict[str, np.ndarray]) -> None:
        """Load a state exported by State.to_arrays and continue from it exactly."""
        self.state.load_arrays(arrays)
        self.state.reverse = self.search.reverse_for(self.state.slots, self.state.reverse)

    def export_arrays(self) -> dict[str, np.ndarray]:
        """Everything a checkpoint needs, as exact numpy copies: the state, the radii, masses and
        inertias generation grew, the active family table and the control the stages set."""
        m, c = self.model, self.control
        out = self.state.to_arrays()
        out.update(model_radius=m.radius.copy(), model_mass=m.mass.copy(), model_inertia=m.inertia.copy(),
                   model_family_params=m.family_params.copy(), control_facet_velocity=c.facet_velocity.copy(),
                   control_gravity=np.array(c.gravity, np.float64),
                   control_rings_free=np.array([int(c.rings_free)], np.int64))
        return out

    def import_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Continue exactly from ``export_arrays`` output (of a simulation of the same model shape)."""
        m, c = self.model, self.control
        p = m.particle_count
        for name in ("radius", "mass", "inertia"):
            values = np.array(arrays[f"model_{name}"], np.float64)
            setattr(m, name, values)
            device = getattr(m, f"d_{name}")
            padded = np.zeros(device.shape, np.float64)
            padded[:p] = values
            device.from_numpy(padded)
        self.search.min_cell = 2.0 * float(m.radius.max()) + m.skin
        self.set_friction(arrays["model_family_params"])
        c.facet_velocity = np.array(arrays["control_facet_velocity"], np.float64).reshape(-1, 3)
        c.d_facet_velocity.from_numpy(np.pad(c.facet_velocity, ((0, c.d_facet_velocity.shape[0] - len(c.facet_velocity)), (0, 0))))
        c.gravity = tuple(float(g) for g in arrays["control_gravity"])
        c.rings_free = bool(arrays["control_rings_free"][0])
        self.restore(arrays)


def from_config(config: Config) -> Simulation:
    """A simulation of the config's explicitly listed balls and facets."""
    balls = config.balls
    model = build_model(config, np.array([b.radius for b in balls]), np.array([b.density for b in balls]))
    state = State(model, np.array([b.position for b in balls]), np.array([b.velocity for b in balls]),
                  np.array([b.angular_velocity for b in balls]),
                  np.array([f.point for f in config.facets]).reshape(-1, 3))
    control = Control(np.array([f.velocity for f in config.facets]).reshape(-1, 3),
                      gravity=tuple(config.simulation.gravity))
    return Simulation(model, state, control)
