"""Measurement-sphere quantities (PFC `measure` logic) from plain numpy arrays.

Pure functions: arrays in, arrays / frozen dataclasses out; no Taichi, no
solver fields . SI units throughout.

Sources: model.md Formulas 5 ([MQ] PFC measure quantities; PFC 4
porosity-corrected stress); the paper's section 2 (five measurement balls of
radius 0.35 H in the middle of the sample).

Contact-array convention (same as the solver's contact list):

- ball-ball contacts: ``contact_i``, ``contact_j`` (C,) int ball indices;
  ``contact_force`` (C, 3) float [N] is the force ON ball j, ball i receives
  ``-contact_force`` (model.md Formulas notation: F_c acts on piece 2);
  ``contact_point`` (C, 3) float [m].
- ball-wall contacts (cap facets, ring pebbles): ``wall_contact_ball`` (W,)
  int; ``wall_contact_force`` (W, 3) float [N] is the force ON the ball;
  ``wall_contact_point`` (W, 3) float [m].

All contacts passed in are taken as active: the caller drops inactive
(broken, zero-overlap) slots before measuring.

"Inside" means strictly inside: |x - center| < sphere_radius.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Measurement-sphere radius as a fraction of the current specimen height
#: (the paper's section 2: "a radius equal to 0.35 times of sample height").
SPHERE_RADIUS_FACTOR = 0.35


@dataclass(frozen=True)
class SphereMeasurement:
    """What one measurement sphere reports.

    Attributes:
        stress: (3, 3) float64 [Pa], symmetric, compression positive
            (soil mechanics, conventions.md), PFC 4 porosity-corrected Love-Weber.
        strain_rate: (3, 3) float64 [1/s], symmetric, tension positive
            (PFC convention); zeros when fewer than 4 balls are inside.
        porosity: float [-], 1 - solid volume / sphere volume.
        coordination_number: float [-], contacts per ball with centroid inside
            (wall contacts included); 0.0 when no ball is inside.
        ball_count: int, balls whose centroid is inside.
    """

    stress: np.ndarray
    strain_rate: np.ndarray
    porosity: float
    coordination_number: float
    ball_count: int


def _lens_volume(r1, r2, distance) -> np.ndarray:
    """Volume [m^3] of the intersection of two spheres (broadcasting arrays).

    Full smaller sphere when one contains the other (d <= |r1 - r2|), zero when
    apart (d >= r1 + r2), otherwise the lens made of two spherical caps:
    V = pi (r1 + r2 - d)^2 (d^2 + 2 d (r1 + r2) - 3 (r1 - r2)^2) / (12 d).
    """
    r1, r2, d = np.broadcast_arrays(np.asarray(r1, dtype=np.float64),
                                    np.asarray(r2, dtype=np.float64),
                                    np.asarray(distance, dtype=np.float64))
    volume = np.zeros(d.shape)
    contained = d <= np.abs(r1 - r2)
    volume[contained] = 4.0 / 3.0 * np.pi * np.minimum(r1, r2)[contained] ** 3
    lens = ~contained & (d < r1 + r2)
    a, b, dl = r1[lens], r2[lens], d[lens]
    volume[lens] = (np.pi * (a + b - dl) ** 2
                    * (dl * dl + 2.0 * dl * (a + b) - 3.0 * (a - b) ** 2) / (12.0 * dl))
    return volume


def sphere_ball_volume(center, sphere_radius: float, position, radius) -> np.ndarray:
    """Volume of each ball that lies inside a measurement sphere.

    Exact: the full ball volume when the ball is inside, zero when it is
    outside, the sphere-ball lens (two spherical caps) when it is cut, and the
    sphere volume if a ball were to contain the whole sphere
    (model.md Formulas 5, V-bar_b of the porosity).

    Args:
        center: (3,) float [m] sphere centre.
        sphere_radius: float [m].
        position: (N, 3) float [m] ball centres.
        radius: (N,) float [m] ball radii.

    Returns:
        (N,) float64 [m^3].
    """
    position = np.asarray(position, dtype=np.float64).reshape(-1, 3)
    distance = np.linalg.norm(position - np.asarray(center, dtype=np.float64), axis=1)
    return _lens_volume(sphere_radius, np.asarray(radius, dtype=np.float64).reshape(-1), distance)


def contact_overlap_volume(r1, r2, distance) -> np.ndarray:
    """Lens volume shared by two overlapping balls.

    Args:
        r1, r2: float or array [m] ball radii.
        distance: float or array [m] centre-to-centre distance.

    Returns:
        float64 array [m^3] of the broadcast shape (0-d for scalars): zero when
        not overlapping (touching included), the smaller ball when one
        contains the other (concentric included).
    """
    return _lens_volume(r1, r2, distance)


def strain_rate(position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    """Best-fit symmetric velocity gradient [1/s], tension positive.

    model.md Formulas 5: alpha = (sum v~ (x) x~)(sum x~ (x) x~)^-1 with
    fluctuations about the means; eps_dot = sym(alpha). Zeros for fewer than
    4 balls or a degenerate (coplanar) set, where alpha is not determined.
    """
    if len(position) < 4:
        return np.zeros((3, 3))
    x = position - position.mean(axis=0)
    v = velocity - velocity.mean(axis=0)
    moment = x.T @ x  # sum x~ (x) x~, symmetric
    velocity_moment = v.T @ x  # sum v~ (x) x~
    try:
        # alpha = A M^-1  <=>  alpha^T = M^-1 A^T (M symmetric)
        alpha = np.linalg.solve(moment, velocity_moment.T).T
    except np.linalg.LinAlgError:
        return np.zeros((3, 3))
    return 0.5 * (alpha + alpha.T)


def measure_sphere(center, sphere_radius: float, position, radius, velocity,
                   contact_i, contact_j, contact_force, contact_point,
                   wall_contact_ball, wall_contact_force, wall_contact_point) -> SphereMeasurement:
    """Stress, strain rate, porosity and coordination number in one sphere.

    PFC measure logic (model.md Formulas 5; contact-array convention in
    the module docstring):

    - porosity n = 1 - V_mat / V_sphere with V_mat = sum of the exact ball
      volumes inside the sphere (cut balls by their lens) minus the overlap
      lens of every ball-ball contact whose contact point is inside. Ball-wall
      overlaps are not subtracted (walls carry no volume).
    - stress (PFC 4, porosity corrected), compression positive:
      sigma_ij = -[(1 - n) / sum_p V_p] sum_p sum_(c of p) (x_c - x_p)_i F_j^(c on p),
      symmetrised; p runs over balls with centroid inside (full volumes V_p),
      c over all their contacts, wall contacts included. For a compressive
      contact the branch x_c - x_p and the force on p are opposed, so the
      double sum is negative and the leading minus makes it positive: the
      tension-positive Love-Weber tensor is +(1-n)/sum V_p * sum, and the
      minus here is the conventions.md flip to compression positive (PFC reports
      compression negative).
    - strain rate: least-squares velocity gradient of the balls with centroid
      inside, symmetrised, tension positive; zeros if fewer than 4 balls.
    - coordination number: contacts of balls with centroid inside (each
      ball-ball contact counts for both balls, wall contacts included) /
      number of such balls.

    Args:
        center: (3,) float [m]; sphere_radius: float [m].
        position: (N, 3) float [m]; radius: (N,) float [m];
        velocity: (N, 3) float [m/s].
        contact_i, contact_j: (C,) int; contact_force: (C, 3) float [N] on
            ball j; contact_point: (C, 3) float [m].
        wall_contact_ball: (W,) int; wall_contact_force: (W, 3) float [N] on
            the ball; wall_contact_point: (W, 3) float [m].

    Returns:
        SphereMeasurement.
    """
    center = np.asarray(center, dtype=np.float64)
    position = np.asarray(position, dtype=np.float64).reshape(-1, 3)
    radius = np.asarray(radius, dtype=np.float64).reshape(-1)
    velocity = np.asarray(velocity, dtype=np.float64).reshape(-1, 3)
    contact_i = np.asarray(contact_i, dtype=np.int64).reshape(-1)
    contact_j = np.asarray(contact_j, dtype=np.int64).reshape(-1)
    contact_force = np.asarray(contact_force, dtype=np.float64).reshape(-1, 3)
    contact_point = np.asarray(contact_point, dtype=np.float64).reshape(-1, 3)
    wall_contact_ball = np.asarray(wall_contact_ball, dtype=np.int64).reshape(-1)
    wall_contact_force = np.asarray(wall_contact_force, dtype=np.float64).reshape(-1, 3)
    wall_contact_point = np.asarray(wall_contact_point, dtype=np.float64).reshape(-1, 3)
    ball_count_total = len(position)

    inside = np.linalg.norm(position - center, axis=1) < sphere_radius
    ball_count = int(inside.sum())
    sphere_volume = 4.0 / 3.0 * np.pi * sphere_radius ** 3

    # Porosity (model.md Formulas 5, [MQ]).
    point_inside = np.linalg.norm(contact_point - center, axis=1) < sphere_radius
    pair_distance = np.linalg.norm(position[contact_j] - position[contact_i], axis=1)
    overlap = contact_overlap_volume(radius[contact_i], radius[contact_j], pair_distance)
    solid_volume = (sphere_ball_volume(center, sphere_radius, position, radius).sum()
                    - overlap[point_inside].sum())
    porosity = float(1.0 - solid_volume / sphere_volume)

    # Stress (model.md Formulas 5, PFC 4): sum over balls inside of
    # branch (x_c - x_p) (x) force on p, each contact seen from each side.
    branch_force_sum = np.zeros((3, 3))
    on_i = inside[contact_i]
    branch_force_sum += np.einsum("ci,cj->ij", contact_point[on_i] - position[contact_i[on_i]],
                            -contact_force[on_i])
    on_j = inside[contact_j]
    branch_force_sum += np.einsum("ci,cj->ij", contact_point[on_j] - position[contact_j[on_j]],
                            contact_force[on_j])
    on_w = inside[wall_contact_ball]
    branch_force_sum += np.einsum("ci,cj->ij",
                            wall_contact_point[on_w] - position[wall_contact_ball[on_w]],
                            wall_contact_force[on_w])
    ball_volume_inside = (4.0 / 3.0 * np.pi * radius[inside] ** 3).sum()
    if ball_count:
        stress = -(1.0 - porosity) / ball_volume_inside * 0.5 * (branch_force_sum + branch_force_sum.T)
    else:
        stress = np.zeros((3, 3))

    # Coordination number ([MQ]): wall contacts count for their ball.
    contacts_per_ball = (np.bincount(contact_i, minlength=ball_count_total)
                         + np.bincount(contact_j, minlength=ball_count_total)
                         + np.bincount(wall_contact_ball, minlength=ball_count_total))
    coordination_number = float(contacts_per_ball[inside].sum() / ball_count) if ball_count else 0.0

    return SphereMeasurement(stress=stress,
                             strain_rate=strain_rate(position[inside], velocity[inside]),
                             porosity=porosity,
                             coordination_number=coordination_number,
                             ball_count=ball_count)


def measurement_sphere_radius(height: float) -> float:
    """Measurement-sphere radius [m] = 0.35 * specimen height [m] (the paper's section 2)."""
    return SPHERE_RADIUS_FACTOR * height


def five_sphere_centers(specimen_radius: float, height: float, z_bottom: float = 0.0) -> np.ndarray:
    """Centres of the paper's five measurement spheres.

    One sphere at the centre of the sample (x = y = 0, mid-height) and four
    next to it along +x, -x, +y, -y (the paper's section 2, Fig. 8), all of
    radius ``measurement_sphere_radius(height)`` = 0.35 H. The paper gives no
    spacing; we put the side centres at 0.7 H from the axis, i.e. touching but
    not overlapping the centre sphere. If that would push a side sphere past
    the specimen radius (0.7 H + 0.35 H > specimen_radius) the side centres
    move inwards to specimen_radius - 0.35 H so every sphere stays inside the
    specimen (the side spheres then overlap the centre one). Vertically the
    spheres always fit: 0.35 H < H / 2.

    Args:
        specimen_radius: float [m] cylinder radius.
        height: float [m] current specimen height.
        z_bottom: float [m] bottom-cap height.

    Returns:
        (5, 3) float64 [m], rows in the order centre, +x, -x, +y, -y.

    Raises:
        ValueError: if height <= 0 or the centre sphere itself does not fit
            (specimen_radius < 0.35 H).
    """
    if height <= 0.0:
        raise ValueError(f"height must be > 0, got {height}")
    sphere_radius = measurement_sphere_radius(height)
    if specimen_radius < sphere_radius:
        raise ValueError(f"specimen_radius {specimen_radius} m is smaller than the measurement-sphere "
                         f"radius 0.35*H = {sphere_radius} m")
    offset = min(2.0 * sphere_radius, specimen_radius - sphere_radius)
    z_mid = z_bottom + 0.5 * height
    return np.array([[0.0, 0.0, z_mid],
                     [offset, 0.0, z_mid],
                     [-offset, 0.0, z_mid],
                     [0.0, offset, z_mid],
                     [0.0, -offset, z_mid]])
