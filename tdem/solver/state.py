"""Dynamic state (advanced by kernels) and control (written by stages).

The whole state, contact history and grown radii included, round-trips
through plain numpy arrays exactly (``State.to_arrays`` / ``State.load_arrays``),
which is what checkpoints build on.
"""

from __future__ import annotations

import numpy as np
import taichi as ti

from tdem.solver import laws, storage
from tdem.solver.boundaries import boundaries_for
from tdem.solver.launch import launcher, set_vector
from tdem.solver.storage import (GRAVITY, RINGS_FREE, BALL_FORCE, BALL_TORQUE, INERTIA, MASS, NET_FORCE, RADIUS, REF, V, W, X,
                      BallOrder, View, scalars, vectors, vectors64)
from tdem.solver.model import Model
from tdem.solver.neighbors import INITIAL_REVERSE_CAPACITY, ContactSlots, ReverseList
from tdem.solver.periodic import GRADIENT, PeriodicCell



class State:
    """Positions, velocities, spins, sizes and contact history of one run.

    px: (2, P) vec3 f64: [X] position [m], [REF] position at the last neighbour rebuild.
    pv: (5, P) vec3 of the real type (f64, or f32 in mixed precision): [V] velocity (mid-step)
    [m/s], [W] spin [rad/s], [BALL_FORCE], [BALL_TORQUE] the contact loop's ball-side sums,
    [NET_FORCE] the last undamped resultant incl. gravity [N] (balls only).
    ps: (3, P) real: [RADIUS] [m], [MASS] [kg], [INERTIA] [kg m^2], current values
    (radius expansion grows them).
    motion: (2,) f64 max displacement since rebuild, max speed since last check.
    slots: the ball-ball/ball-pebble contact list; reverse: its partner index
    (both replaced at rebuilds).
    boundaries: tdem.solver.boundaries objects (planes, then rings); their quantities are
    also reachable as views under their checkpoint names (facet_point, ring_position, ...).
    Host views of pv and ps: position, velocity, spin, reference_position,
    ball_force, ball_torque, net_force, radius, mass, inertia.
    step: steps taken; steps_to_check: steps until the next rebuild check.
    order: where each ball is kept on the device (tdem.solver.storage.BallOrder; tdem.solver.reorder moves them);
    every host view of a quantity per ball shows the balls by id.
    """

    # What a checkpoint holds (ball_force and ball_torque are rewritten by every step before use).
    ARRAYS = ("position", "velocity", "spin", "reference_position", "net_force", "radius", "mass", "inertia",
              "motion")
    SLOT_ARRAYS = ContactSlots.NAMES
    VIEWS = {"position": ("px", X), "velocity": ("pv", V), "spin": ("pv", W), "reference_position": ("px", REF),
             "ball_force": ("pv", BALL_FORCE), "ball_torque": ("pv", BALL_TORQUE), "net_force": ("pv", NET_FORCE),
             "radius": ("ps", RADIUS), "mass": ("ps", MASS), "inertia": ("ps", INERTIA)}

    def __init__(self, model: Model, position: np.ndarray, velocity: np.ndarray, spin: np.ndarray,
                 facet_point: np.ndarray):
        p, b = model.particle_count, model.ball_count
        self.particle_count = p
        self.px = vectors64(2, p)
        self.pv = vectors(5, p)
        self.ps = scalars(float, 3, p)
        self.motion = scalars(ti.f64, 2)
        px = np.zeros((2, max(p, 1), 3))
        for row, values in ((X, position), (REF, position)):
            px[row, :p] = np.asarray(values, np.float64).reshape(p, 3)
        self.px.from_numpy(px)
        pv = np.zeros((5, max(p, 1), 3), storage.real_numpy())
        for row, values in ((V, velocity), (W, spin)):
            pv[row, :p] = np.asarray(values, np.float64).reshape(p, 3)
        self.pv.from_numpy(pv)
        ps = np.zeros((3, max(p, 1)), storage.real_numpy())
        ps[:, :p] = [model.initial_radius, model.initial_mass, model.initial_inertia]
        self.ps.from_numpy(ps)
        self.order = BallOrder(b)
        for name, (array, row) in self.VIEWS.items():
            setattr(self, name, View(getattr(self, array), row=row, per_ball=True))
        self.boundaries = boundaries_for(model, facet_point)
        self.planes = self.boundaries[0]
        self.rings = self.boundaries[1] if len(self.boundaries) > 1 else None
        self.grips = self.boundaries[2]
        self.cell = PeriodicCell(model)
        if model.periodic:
            self.boundaries = (*self.boundaries, self.cell)
        # The boundaries' quantities by their checkpoint names (one View each: ball views map ids).
        self.boundary_views = {key: view for boundary in self.boundaries for key, view in boundary.views().items()}
        for key, view in self.boundary_views.items():
            setattr(self, key, view)
        for name in (*self.VIEWS, *self.boundary_views):
            getattr(self, name).order = self.order
        self.slots = ContactSlots(b, model.initial_slots * b, periodic=model.periodic)
        self.reverse = ReverseList(p, INITIAL_REVERSE_CAPACITY)
        self.step = 0
        self.steps_to_check = 0
        self.needs_rebuild = True

    def step_arguments(self) -> dict:
        """The state's part of the step kernel's arguments, by the kernel's parameter names (the contact
        list's arrays are replaced at rebuilds: ask again after one)."""
        slots, planes, rings = self.slots, self.planes, self.rings
        return {"px": self.px, "pv": self.pv, "ps": self.ps, "motion": self.motion, "start": slots.start,
                "count": slots.count, "sv": slots.sv, "sl": slots.sl, "si": slots.si, "rev": self.reverse.rev,
                "fg": planes.fg, "fv": planes.fv, "fa": planes.fa, "near": planes.near, "rv": rings.rv, "bv": rings.bv,
                "bi": rings.bi, "block": rings.block, "image": slots.image, "cell": self.cell.cell}

    def radii(self) -> np.ndarray:
        """(P,) current radii [m] (a host copy, balls by id)."""
        return self.radius.to_numpy()[: self.particle_count]

    def ball_arrays(self) -> list:
        """(array, axis) of every device array indexed by ball (particles, balls first), in the State and
        its boundaries: what moves with the balls (tdem.solver.reorder, which rewrites the contact list itself)."""
        own = [(self.px, 1), (self.pv, 1), (self.ps, 1)]
        return own + [entry for boundary in self.boundaries for entry in boundary.ball_arrays()]

    def live_pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ball id, partner id, slot) of each listed pair in contact (ContactSlots.live_pairs with the
        balls' device indices mapped to their ids; pebbles and grips keep their indices)."""
        owner, partner, index = self.slots.live_pairs()
        return self.order.particle_ids(owner), self.order.particle_ids(partner), index

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Every dynamic quantity as numpy arrays (exact copies)."""
        out = {name: getattr(self, name).to_numpy() for name in self.ARRAYS}
        out.update({key: view.to_numpy() for key, view in self.boundary_views.items()})
        for name in self.slots.names():
            out[f"slots_{name}"] = getattr(self.slots, name).to_numpy()
        out["counters"] = np.array([self.step, self.steps_to_check, int(self.needs_rebuild)], np.int64)
        if self.order.ids is not None:  # the slots are in device order
            out["ball_order"] = self.order.ids.copy()
        return out

    def load_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore from ``to_arrays`` output; the caller rebuilds the reverse list."""
        ids = arrays.get("ball_order")
        self.order.ids = None if ids is None else np.asarray(ids, np.int64).copy()
        for name in self.ARRAYS:
            getattr(self, name).from_numpy(arrays[name])
        for key, view in self.boundary_views.items():
            view.from_numpy(arrays[key])
        self.slots = ContactSlots.from_arrays(arrays)
        self.step, self.steps_to_check, needs_rebuild = (int(v) for v in arrays["counters"])
        self.needs_rebuild = bool(needs_rebuild)


class Control:
    """What stages set, mirrored on the device: facet velocities (F, 3) [m/s], cap-grip shifts (F, 3) [m],
    gravity (3,) [m/s^2], whether rings are free (pushed by the balls) or kinematic, each ring's
    prescribed velocity while kinematic (R, 3) [m/s] (x-y used; zero holds it), and the active
    contact-family table (3, 7) (e.g. frictionless expansion).

    In a periodic cell, the velocity gradient of its affine field (3,) [1/s] (tdem.solver.periodic).

    Device arrays: facet_velocity_d (F,) vec3 f64, ring_drive_d (R,) vec3 f64, values (7,) f64 (GRAVITY..,
    RINGS_FREE, GRADIENT..), params (3, 9) of the real type (the table with tdem.solver.laws.with_derived
    columns).
    """

    def __init__(self, facet_velocity: np.ndarray, gravity=(0.0, 0.0, 0.0), rings_free: bool = True,
                 family_params: np.ndarray | None = None, ring_count: int = 0):
        self.facet_velocity = np.asarray(facet_velocity, np.float64).reshape(-1, 3).copy()
        self.facet_velocity_d = vectors64(len(self.facet_velocity))
        # Where each facet's cap grips sit relative to its point + offset (tdem.solver.boundaries.CapGrips):
        # nonzero while the generate stage holds the plane in front of the grips.
        self.grip_shift = np.zeros_like(self.facet_velocity)
        self.grip_shift_d = vectors64(len(self.facet_velocity))
        self.ring_drive = np.zeros((int(ring_count), 3))
        self.ring_drive_d = vectors64(ring_count)
        self.values = scalars(ti.f64, GRADIENT + 3)
        self.params = scalars(float, 3, laws.DEVICE_PARAM_COUNT)
        self._values = np.zeros(GRADIENT + 3)
        self.gravity = gravity
        self.rings_free = rings_free
        self.family_params = np.zeros((3, 7)) if family_params is None else family_params
        storage.load(self.facet_velocity_d, self.facet_velocity)

    def step_arguments(self) -> dict:
        """The control's part of the step kernel's arguments, by the kernel's parameter names."""
        return {"facet_velocity": self.facet_velocity_d, "ring_drive": self.ring_drive_d,
                "grip_shift": self.grip_shift_d, "params": self.params, "control": self.values}

    def set_grip_shift(self, index: int, shift: np.ndarray) -> None:
        self.grip_shift[index] = shift
        launcher(set_vector)(self.grip_shift_d, index, *self.grip_shift[index].tolist())

    def set_ring_drive(self, velocity: np.ndarray) -> None:
        """Every ring's prescribed velocity (R, 3) [m/s] from the next step, used while the rings are not
        free (x-y only: the rings are fixed in z)."""
        velocity = np.asarray(velocity, np.float64).reshape(self.ring_drive.shape)
        self.ring_drive = velocity.copy()
        if len(velocity):  # the shear stage writes it with every cap velocity: one copy, no read-back
            self.ring_drive_d.from_numpy(velocity)

    def set_facet_velocity(self, index: int, velocity: np.ndarray) -> None:
        """Facet ``index`` translates at ``velocity`` [m/s] from the next step (the servo writes it every
        few steps: one graph launch, no Python-side element writes)."""
        self.facet_velocity[index] = velocity
        launcher(set_vector)(self.facet_velocity_d, index, *self.facet_velocity[index].tolist())

    @property
    def gravity(self) -> tuple[float, float, float]:
        return tuple(float(g) for g in self._values[GRAVITY:GRAVITY + 3])

    @gravity.setter
    def gravity(self, value) -> None:
        self._values[GRAVITY:GRAVITY + 3] = [float(g) for g in value]
        self.values.from_numpy(self._values)

    @property
    def gradient(self) -> np.ndarray:
        """(3,) dvx/dz, dvy/dz, dvz/dz of a periodic cell's affine field [1/s]."""
        return self._values[GRADIENT:GRADIENT + 3].copy()

    @gradient.setter
    def gradient(self, value) -> None:
        self._values[GRADIENT:GRADIENT + 3] = [float(g) for g in value]
        self.values.from_numpy(self._values)

    @property
    def rings_free(self) -> bool:
        return bool(self._values[RINGS_FREE])

    @rings_free.setter
    def rings_free(self, value: bool) -> None:
        self._values[RINGS_FREE] = 1.0 if value else 0.0
        self.values.from_numpy(self._values)

    @property
    def family_params(self) -> np.ndarray:
        return self._family_params.copy()

    @family_params.setter
    def family_params(self, value: np.ndarray) -> None:
        self._family_params = np.array(value, np.float64).reshape(3, laws.FAMILY_PARAM_COUNT)
        self.params.from_numpy(laws.with_derived(self._family_params).astype(storage.real_numpy()))
