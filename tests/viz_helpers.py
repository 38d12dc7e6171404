"""Synthetic `Frame`s for the visualisation tests (kept out of the package on purpose)."""

from __future__ import annotations

import numpy as np

from tdem.viz.frame import Frame
from tdem.viz.frames import rose_diagram

SPECIMEN_RADIUS = 0.035  # [m], the VDDCSS specimen (70 mm diameter)
SPECIMEN_HEIGHT = 0.02  # [m]
RING_HEIGHT = 0.00116  # [m]


def grip_layer(spacing: float = 0.004, radius: float = 0.0012, *, bottom_z: float = 0.0,
               top_z: float = SPECIMEN_HEIGHT, face_radius: float = SPECIMEN_RADIUS) -> tuple[np.ndarray, np.ndarray]:
    """(positions (G, 3), radii (G,)) of grips resting on both cap faces: a square grid inside the face."""
    axis = np.arange(-face_radius, face_radius + 1e-12, spacing)
    x, y = (a.ravel() for a in np.meshgrid(axis, axis))
    inside = np.hypot(x, y) <= face_radius - radius
    x, y = x[inside], y[inside]
    bottom = np.stack([x, y, np.full(len(x), bottom_z + radius)], axis=1)
    top = np.stack([x, y, np.full(len(x), top_z - radius)], axis=1)
    position = np.concatenate([bottom, top])
    return position, np.full(len(position), radius)


def example_frame(n: int = 60, seed: int = 0, *, n_contacts: int | None = None, n_rings: int = 4,
                  step: int = 0, time: float = 0.0, stage: str = "shear", grips: bool = False) -> Frame:
    """A random but plausible frame: `n` balls in the specimen cylinder, random contacts, rings and a rose
    (and with `grips`, a grid of grips on both cap faces, `grip_layer`)."""
    rng = np.random.default_rng(seed)
    radius = rng.uniform(0.0009, 0.0016, n)
    angle = rng.uniform(0.0, 2.0 * np.pi, n)
    r = 0.9 * SPECIMEN_RADIUS * np.sqrt(rng.uniform(0.0, 1.0, n))
    position = np.stack([r * np.cos(angle), r * np.sin(angle), rng.uniform(0.002, SPECIMEN_HEIGHT - 0.002, n)], 1)
    displacement = np.stack([0.2 * position[:, 2], np.zeros(n), np.zeros(n)], axis=1)
    velocity = rng.normal(scale=1e-3, size=(n, 3))
    n_contacts = 2 * n if n_contacts is None else n_contacts
    first = rng.integers(0, n, n_contacts)
    pairs = np.stack([first, (first + rng.integers(1, n, n_contacts)) % n], axis=1)  # no ball with itself
    normal = position[pairs[:, 1]] - position[pairs[:, 0]]
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    force = rng.exponential(1.0, n_contacts)
    bin_deg, mean_force, density = rose_diagram(normal, force)
    ring_z = (np.arange(n_rings) + 0.5) * RING_HEIGHT
    return Frame(
        step=step, time=time, stage=stage, position=position, radius=radius,
        displacement=displacement, velocity=velocity,
        contact_segments=np.stack([position[pairs[:, 0]], position[pairs[:, 1]]], axis=1),
        contact_force=force,
        ring_position=np.stack([np.zeros(n_rings), np.zeros(n_rings), ring_z], axis=1),
        ring_inner_radius=SPECIMEN_RADIUS, ring_height=RING_HEIGHT,
        cap_top_z=SPECIMEN_HEIGHT, cap_bottom_position=np.zeros(3), specimen_radius=SPECIMEN_RADIUS,
        scalars={"stress_ratio": 0.1 + 0.01 * step, "vertical_stress": 2.0e5},
        rose_bin_deg=bin_deg, rose_mean_force=mean_force, rose_density=density,
        **(dict(zip(("grip_position", "grip_radius"), grip_layer())) if grips else {}),
    )


def sphere_frame(position, radius, *, segments=None, force=None, specimen_radius: float = SPECIMEN_RADIUS,
                 height: float = SPECIMEN_HEIGHT) -> Frame:
    """A frame holding exactly the given spheres (and contact segments), with no rings and no rose."""
    position = np.asarray(position, dtype=np.float64).reshape(-1, 3)
    n = position.shape[0]
    segments = np.zeros((0, 2, 3)) if segments is None else np.asarray(segments, dtype=np.float64)
    force = np.zeros(0) if force is None else np.asarray(force, dtype=np.float64)
    return Frame(
        step=0, time=0.0, stage="test", position=position, radius=np.broadcast_to(radius, (n,)),
        displacement=np.zeros((n, 3)), velocity=np.zeros((n, 3)),
        contact_segments=segments, contact_force=force, ring_position=np.zeros((0, 3)),
        ring_inner_radius=specimen_radius, ring_height=RING_HEIGHT, cap_top_z=height,
        cap_bottom_position=np.zeros(3), specimen_radius=specimen_radius,
    )
