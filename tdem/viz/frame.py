"""`Frame`: the plain-numpy picture of one output step that every sink consumes.

Sinks (PNG frames, rerun logger) read only a `Frame`, never solver fields
, so they can be tested with synthetic data and driven
offline from `results.h5`.
"""

from __future__ import annotations

import dataclasses

import numpy as np


def _f64(value, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    """`value` as a float64 array of shape (n, *shape_tail); raise ValueError naming `name` otherwise."""
    array = np.asarray(value, dtype=np.float64)
    if array.size == 0:
        array = array.reshape((0, *shape_tail))
    if array.ndim != 1 + len(shape_tail) or array.shape[1:] != shape_tail:
        raise ValueError(f"Frame.{name} must have shape (n, {', '.join(map(str, shape_tail))}), got {array.shape}")
    return array


@dataclasses.dataclass(frozen=True, eq=False)
class Frame:
    """Everything a sink needs for one picture or log entry (SI units, z up).

    Arrays are coerced to float64 on construction and their shapes checked;
    ring and rose arrays may be empty (R = 0, B = 0) for scenes without them.

    Attributes:
        step: solver step number.
        time: simulated time [s].
        stage: stage name, e.g. "consolidate", "shear".
        position: (N, 3) float64, particle centres [m].
        radius: (N,) float64, particle radii [m].
        displacement: (N, 3) float64, displacement since a reference such as the stage start [m].
        velocity: (N, 3) float64, particle velocities [m/s].
        contact_segments: (C, 2, 3) float64, centre-to-centre segments of ball-ball contacts [m].
        contact_force: (C,) float64, normal force magnitude of each contact [N].
        ring_position: (R, 3) float64, ring centres, z at ring mid-height [m].
        ring_inner_radius: inner radius of the rings [m].
        ring_height: height of one ring [m].
        cap_top_z: height of the top cap plane [m].
        cap_bottom_position: (3,) float64, a point of the bottom cap plane (x-y = shear offset) [m].
        specimen_radius: nominal specimen radius [m].
        scalars: named scalar measurements, e.g. "stress_ratio", "vertical_stress" [Pa], "psi_deg".
        rose_bin_deg: (B,) float64, rose bin centres in [0, 180) [deg].
        rose_mean_force: (B,) float64, mean normal force per bin [N].
        rose_density: (B,) float64, fraction of contacts per bin (sums to 1 when contacts exist).
        grip_position: (G, 3) float64, centres of the caps' grips (glued balls or ridge pebbles,
            `[caps] kind`), which move rigidly with their cap; G = 0 for flat caps [m].
        grip_radius: (G,) float64, grip radii [m].
        failed: the state the run failed in (its snapshot has the attribute ``failure``).
    """

    step: int
    time: float
    stage: str
    position: np.ndarray
    radius: np.ndarray
    displacement: np.ndarray
    velocity: np.ndarray
    contact_segments: np.ndarray
    contact_force: np.ndarray
    ring_position: np.ndarray
    ring_inner_radius: float
    ring_height: float
    cap_top_z: float
    cap_bottom_position: np.ndarray
    specimen_radius: float
    scalars: dict[str, float] = dataclasses.field(default_factory=dict)
    rose_bin_deg: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    rose_mean_force: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    rose_density: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    grip_position: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 3)))
    grip_radius: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))
    failed: bool = False
    periodic: bool = False  # a periodic cell's balls, centred on the z axis: no caps or rings to draw

    def __post_init__(self):
        # Frozen: normalise through object.__setattr__ so every sink can rely on dtype and shape.
        def put(name, value):
            object.__setattr__(self, name, value)

        put("step", int(self.step))
        put("time", float(self.time))
        put("stage", str(self.stage))
        put("position", _f64(self.position, (3,), "position"))
        n = self.position.shape[0]
        put("radius", _f64(self.radius, (), "radius"))
        put("displacement", _f64(self.displacement, (3,), "displacement"))
        put("velocity", _f64(self.velocity, (3,), "velocity"))
        for name, array in (("radius", self.radius), ("displacement", self.displacement), ("velocity", self.velocity)):
            if array.shape[0] != n:
                raise ValueError(f"Frame.{name} has {array.shape[0]} rows, position has {n}")
        put("contact_segments", _f64(self.contact_segments, (2, 3), "contact_segments"))
        put("contact_force", _f64(self.contact_force, (), "contact_force"))
        if self.contact_force.shape[0] != self.contact_segments.shape[0]:
            raise ValueError(f"Frame.contact_force has {self.contact_force.shape[0]} rows, "
                             f"contact_segments has {self.contact_segments.shape[0]}")
        put("ring_position", _f64(self.ring_position, (3,), "ring_position"))
        for name in ("ring_inner_radius", "ring_height", "cap_top_z", "specimen_radius"):
            put(name, float(getattr(self, name)))
        bottom = np.asarray(self.cap_bottom_position, dtype=np.float64)
        if bottom.shape != (3,):
            raise ValueError(f"Frame.cap_bottom_position must have shape (3,), got {bottom.shape}")
        put("cap_bottom_position", bottom)
        put("scalars", {str(k): float(v) for k, v in self.scalars.items()})
        put("rose_bin_deg", _f64(self.rose_bin_deg, (), "rose_bin_deg"))
        put("rose_mean_force", _f64(self.rose_mean_force, (), "rose_mean_force"))
        put("rose_density", _f64(self.rose_density, (), "rose_density"))
        b = self.rose_bin_deg.shape[0]
        if self.rose_mean_force.shape[0] != b or self.rose_density.shape[0] != b:
            raise ValueError("Frame.rose_bin_deg, rose_mean_force and rose_density must have the same length")
        put("grip_position", _f64(self.grip_position, (3,), "grip_position"))
        put("grip_radius", _f64(self.grip_radius, (), "grip_radius"))
        if self.grip_radius.shape[0] != self.grip_position.shape[0]:
            raise ValueError(f"Frame.grip_radius has {self.grip_radius.shape[0]} rows, "
                             f"grip_position has {self.grip_position.shape[0]}")

    @property
    def particle_count(self) -> int:
        """Number of particles N."""
        return self.position.shape[0]

    @property
    def contact_count(self) -> int:
        """Number of ball-ball contacts C."""
        return self.contact_segments.shape[0]

    @property
    def grip_count(self) -> int:
        """Number of cap grips G (0 for flat caps)."""
        return self.grip_position.shape[0]

    @property
    def specimen_height(self) -> float:
        """Current specimen height, top cap z minus bottom cap z [m]."""
        return self.cap_top_z - float(self.cap_bottom_position[2])


def _circles(centres: np.ndarray, radius: float, n_segments: int) -> np.ndarray:
    """Closed horizontal circles: (K, n_segments + 1, 3) float64 for (K, 3) centres [m]."""
    angle = np.linspace(0.0, 2.0 * np.pi, n_segments + 1)
    angle[-1] = 0.0  # close the polyline exactly on its first point
    ring = np.stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)], axis=1) * radius
    return centres[:, None, :] + ring[None, :, :]


def ring_outlines(frame: Frame, n_segments: int = 64) -> np.ndarray:
    """Top and bottom inner edges of every ring as closed polylines.

    Returns (2R, n_segments + 1, 3) float64 [m]: for ring k, row 2k is its bottom
    edge and row 2k + 1 its top edge, each a circle of `ring_inner_radius`.
    """
    half = np.array([0.0, 0.0, 0.5 * frame.ring_height])
    centres = np.empty((2 * frame.ring_position.shape[0], 3))
    centres[0::2] = frame.ring_position - half
    centres[1::2] = frame.ring_position + half
    return _circles(centres, frame.ring_inner_radius, n_segments)



CAP_THICKNESS = 0.1
"""Drawn thickness of a cap plate, as a fraction of the specimen radius (a picture, not the apparatus)."""


@dataclasses.dataclass(frozen=True)
class CapPlate:
    """One cap drawn as a solid disc outside the specimen: centre of the disc, its radius, thickness [m].

    `face_z` is the cap plane (the face the specimen rests on or under); the
    plate extends `thickness` away from the specimen from there.
    """

    center: np.ndarray
    radius: float
    thickness: float
    face_z: float


def cap_plates(frame: Frame) -> tuple[CapPlate, CapPlate]:
    """(bottom, top) cap plates: discs of `specimen_radius`, `CAP_THICKNESS` x radius thick, outside the specimen.

    The bottom one is centred under `cap_bottom_position` (so it shows the shear
    offset), the top one on the z axis, which the top cap never leaves. A cap
    with grips is drawn from the face its grips rest on (the grips below the
    specimen's mid-height are the bottom cap's): while generating, the cap's
    plane stands in front of its grips (docs: the apparatus, the caps), and the plate
    stays behind them.
    """
    thickness = CAP_THICKNESS * frame.specimen_radius
    bottom = np.asarray(frame.cap_bottom_position, float)
    low, high = float(bottom[2]), frame.cap_top_z
    if frame.grip_count:
        z, r = frame.grip_position[:, 2], frame.grip_radius
        below = z < 0.5 * (low + high)
        if below.any():
            low = min(low, float(np.min(z[below] - r[below])))
        if (~below).any():
            high = max(high, float(np.max(z[~below] + r[~below])))
    return (CapPlate(center=np.array([bottom[0], bottom[1], low - 0.5 * thickness]), radius=frame.specimen_radius,
                     thickness=thickness, face_z=low),
            CapPlate(center=np.array([0.0, 0.0, high + 0.5 * thickness]), radius=frame.specimen_radius,
                     thickness=thickness, face_z=high))
