"""Dynamic state (advanced by kernels) and control (written by stages).

The whole state, contact history included, round-trips through plain numpy
arrays exactly (``State.to_arrays`` / ``State.from_arrays``), which is what
checkpoints build on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import taichi as ti

from .integrate import BLOCK
from .model import Model
from .neighbors import ContactSlots, ReverseList


def _vec3(count: int, values: np.ndarray | None = None) -> ti.Ndarray:
    arr = ti.Vector.ndarray(3, ti.f64, shape=max(count, 1))
    arr.fill(0.0)
    if values is not None and count:
        padded = np.zeros((max(count, 1), 3))
        padded[:count] = values
        arr.from_numpy(padded)
    return arr


def _table(rows: int, cols: int, dtype, vector: bool) -> ti.Ndarray:
    shape = (max(rows, 1), max(cols, 1))
    arr = ti.Vector.ndarray(3, dtype, shape=shape) if vector else ti.ndarray(dtype, shape=shape)
    arr.fill(0)
    return arr


class State:
    """Positions, velocities, spins and contact history of one run.

    position, velocity, spin: (P,) vec3 f64 [m], [m/s] (mid-step), [rad/s].
    reference_position: (P,) vec3 f64, positions at the last neighbour rebuild.
    ball_force, ball_torque: (B,) vec3 f64 work arrays of the contact kernel.
    net_force: (B,) vec3 f64 last undamped resultant on each ball incl. gravity [N].
    slots: the ball-ball/ball-pebble contact list; reverse: its partner index.
    facet_point: (F,) vec3 f64 current point of each plane [m].
    facet_shear, facet_roll, facet_force: (B, F) vec3 f64; facet_active: (B, F) i32.
    ring_position, ring_velocity, ring_force: (R,) vec3 f64 ring centre [m],
    velocity [m/s] and the balls' resultant load on it [N].
    ring_contact, ring_shear, ring_roll, ring_active, ring_contact_force: (B,) smooth
    rings only: each ball's ring, its contact history and the force on the ball.
    motion: (2,) f64 max displacement since rebuild, max speed since last check.
    step: steps taken; steps_to_check: steps until the next rebuild check.
    """

    ARRAY_NAMES = ("position", "velocity", "spin", "reference_position", "facet_point",
                   "facet_shear", "facet_roll", "facet_active", "facet_force", "motion",
                   "ring_position", "ring_velocity", "ring_contact", "ring_shear", "ring_roll", "ring_active",
                   "ring_contact_force")

    def __init__(self, model: Model, position: np.ndarray, velocity: np.ndarray, spin: np.ndarray,
                 facet_point: np.ndarray):
        p, b, f = model.particle_count, model.ball_count, model.facet_count
        self.position = _vec3(p, position)
        self.velocity = _vec3(p, velocity)
        self.spin = _vec3(p, spin)
        self.reference_position = _vec3(p, position)
        self.ball_force = _vec3(b)
        self.ball_torque = _vec3(b)
        self.net_force = _vec3(b)
        self.facet_point = _vec3(f, facet_point)
        self.facet_shear = _table(b, f, ti.f64, True)
        self.facet_roll = _table(b, f, ti.f64, True)
        self.facet_force = _table(b, f, ti.f64, True)
        self.facet_active = _table(b, f, ti.i32, False)
        rings = model.rings
        ring_count = rings.count if rings is not None else 0
        ring_centre = np.zeros((ring_count, 3))
        if rings is not None:
            ring_centre[:, 2] = rings.z_center
        self.ring_position = _vec3(ring_count, ring_centre)
        self.ring_velocity = _vec3(ring_count)
        self.ring_force = _vec3(ring_count)
        # Smooth rings: one ring contact per ball (ring index, history, force on the ball).
        self.ring_contact = ti.ndarray(ti.i32, shape=max(b, 1))
        self.ring_contact.fill(-1)
        self.ring_shear = _vec3(b)
        self.ring_roll = _vec3(b)
        self.ring_active = ti.ndarray(ti.i32, shape=max(b, 1))
        self.ring_active.fill(0)
        self.ring_contact_force = _vec3(b)
        self.ring_block_force = _table((b + BLOCK - 1) // BLOCK, ring_count, ti.f64, True)
        self.motion = ti.ndarray(ti.f64, shape=2)
        self.motion.fill(0.0)
        self.slots = ContactSlots(b, model.initial_slots)
        self.reverse = ReverseList(p, model.initial_slots)
        self.step = 0
        self.steps_to_check = 0
        self.needs_rebuild = True

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Every dynamic quantity as numpy arrays (exact copies)."""
        out = {name: getattr(self, name).to_numpy() for name in self.ARRAY_NAMES}
        for name in ("count", "partner", "shear", "roll", "active"):
            out[f"slots_{name}"] = getattr(self.slots, name).to_numpy()
        out["counters"] = np.array([self.step, self.steps_to_check, int(self.needs_rebuild)], np.int64)
        return out

    def load_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore from ``to_arrays`` output; the caller rebuilds the reverse list."""
        for name in self.ARRAY_NAMES:
            getattr(self, name).from_numpy(arrays[name])
        partner = arrays["slots_partner"]
        slots = ContactSlots(partner.shape[0] if self.slots.ball_count else 0, partner.shape[1])
        slots.ball_count = self.slots.ball_count
        for name in ("count", "partner", "shear", "roll", "active"):
            getattr(slots, name).from_numpy(arrays[f"slots_{name}"])
        self.slots = slots
        self.step, self.steps_to_check, needs_rebuild = (int(v) for v in arrays["counters"])
        self.needs_rebuild = bool(needs_rebuild)


@dataclass
class Control:
    """What stages set: facet velocities (F, 3) [m/s], gravity (3,) [m/s^2], whether rings may move."""

    facet_velocity: np.ndarray
    gravity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rings_free: bool = True

    def __post_init__(self) -> None:
        self.facet_velocity = np.asarray(self.facet_velocity, np.float64).reshape(-1, 3)
        self.d_facet_velocity = _vec3(len(self.facet_velocity), self.facet_velocity)

    def set_facet_velocity(self, index: int, velocity: np.ndarray) -> None:
        self.facet_velocity[index] = velocity
        self.d_facet_velocity.from_numpy(self.facet_velocity)
