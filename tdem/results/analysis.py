"""Principal directions, non-coaxiality angles and rose diagrams (pure numpy).

Conventions (conventions.md; model.md Formulas 10):

- Axes: z up. The shear frame is the lab frame turned about z so that the
  shear direction (angle ``direction_rad`` from +x in the x-y plane) becomes
  +x; every angle below is taken in the x-z plane of that frame.
- Stress tensors passed in are compression positive (as reported by
  ``tdem.results.measure``). Strain tensors passed in are tension positive (as the
  strain rate of ``tdem.results.measure``); the strain functions flip them.
- psi, xi: from the vertical (+z) towards +x, in degrees, in (-90, 90].
  In tdem the BOTTOM cap moves +x under a fixed top cap: it drags the
  soil's bottom face (outward normal -z) in +x, so the tension-positive
  sigma_xz = -tau < 0 and the compression-positive sigma'_xz = +tau > 0.
  Hence psi > 0, rising from about 0 after K0 consolidation (sigma'_zz >
  sigma'_xx, sigma'_xz = 0) towards 45 deg, and xi = +45 deg for simple
  shear at constant height.
- Rose / fabric directions: theta from the +x axis towards +z, in degrees,
  folded to [0, 180) because normals are sign-free; vertical = 90 deg, and a
  direction at psi from the vertical has theta = 90 - psi (paper: mean
  contact force at 90 deg after consolidation, 45 deg at 40 % shear strain).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

# An orientation on a bin edge up to rounding (atan2 of sin/cos of 30 deg
# returns 29.999999999999996) goes to the bin that opens there, [30, 40).
_BIN_EDGE_TOLERANCE_DEG = 1e-9


def rotation_to_shear_frame(direction_rad) -> np.ndarray:
    """(..., 3, 3) rotation whose rows are the shear-frame axes in lab coordinates.

    Row 0 is the shear direction (cos a, sin a, 0), row 1 is z x row 0, row 2
    is z, so Q @ v gives lab vector v in shear-frame components.
    """
    angle = np.asarray(direction_rad, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    zero, one = np.zeros_like(angle), np.ones_like(angle)
    return np.stack([np.stack([c, s, zero], axis=-1),
                     np.stack([-s, c, zero], axis=-1),
                     np.stack([zero, zero, one], axis=-1)], axis=-2)


def to_shear_frame(tensor, direction_rad) -> np.ndarray:
    """Rotate second-order tensors about z so the shear direction becomes +x.

    T' = Q T Q^T with Q the lab-to-shear-frame rotation; e.g. direction 90 deg
    (shear along +y) maps T_yz to T'_xz and T_yy to T'_xx.

    Args:
        tensor: (..., 3, 3) float, any units.
        direction_rad: float or array broadcasting with tensor's leading
            shape [rad], shear direction measured from +x towards +y.

    Returns:
        (..., 3, 3) float64, same units.
    """
    q = rotation_to_shear_frame(direction_rad)
    return q @ np.asarray(tensor, dtype=np.float64) @ np.swapaxes(q, -1, -2)


class Principal(NamedTuple):
    """Principal values and axes of a symmetric tensor.

    values: (..., 3) float64, descending (values[..., 0] is sigma_1).
    vectors: (..., 3, 3) float64, column k is the unit axis of values[..., k],
        signed so that its z component is >= 0.
    """

    values: np.ndarray
    vectors: np.ndarray


def principal_stresses(stress) -> Principal:
    """Principal stresses sigma_1 >= sigma_2 >= sigma_3 and their axes.

    Args:
        stress: (..., 3, 3) float [Pa], compression positive (so sigma_1 is the
            major compressive stress); the symmetric part is used.

    Returns:
        Principal(values (..., 3) [Pa] descending, vectors (..., 3, 3) columns).
    """
    stress = np.asarray(stress, dtype=np.float64)
    values, vectors = np.linalg.eigh(0.5 * (stress + np.swapaxes(stress, -1, -2)))
    values, vectors = values[..., ::-1], vectors[..., :, ::-1]
    # eigh's axis sign is arbitrary; pick the upward one so outputs are stable.
    vectors = vectors * np.where(vectors[..., 2:3, :] < 0.0, -1.0, 1.0)
    return Principal(values=values, vectors=vectors)


def psi_deg(stress, direction_rad=0.0) -> np.ndarray:
    """Major principal stress direction psi [deg] from the vertical in the shear plane.

    psi = 1/2 atan2(2 sigma_xz, sigma_zz - sigma_xx) in the shear frame
    (model.md Formulas 10) with a compression-positive tensor; positive
    towards +x (the bottom cap's motion), see the module docstring.

    Args:
        stress: (..., 3, 3) float [Pa], compression positive.
        direction_rad: float or array [rad], shear direction from +x.

    Returns:
        (...) float64 [deg] in (-90, 90].
    """
    s = to_shear_frame(stress, direction_rad)
    return np.degrees(0.5 * np.arctan2(s[..., 0, 2] + s[..., 2, 0], s[..., 2, 2] - s[..., 0, 0]))


def xi_deg(strain_increment, direction_rad=0.0) -> np.ndarray:
    """Major principal strain-increment direction xi [deg] from the vertical.

    The input is TENSION positive (e.g. ``SphereMeasurement.strain_rate``, or
    a strain increment = strain rate * dt; a positive factor does not change
    the angle). It is flipped to compression positive, de' = -de, and
    xi = 1/2 atan2(2 de'_xz, de'_zz - de'_xx) in the shear frame
    (model.md Formulas 10). Bottom cap moving +x at constant height
    (dv_x/dz = -gamma_dot) gives xi = +45 deg; contraction gives xi < 45,
    dilation xi > 45. A zero tensor gives 0.

    Args:
        strain_increment: (..., 3, 3) float [-] or [1/s], tension positive.
        direction_rad: float or array [rad], shear direction from +x.

    Returns:
        (...) float64 [deg] in (-90, 90].
    """
    e = -to_shear_frame(strain_increment, direction_rad)
    return np.degrees(0.5 * np.arctan2(e[..., 0, 2] + e[..., 2, 0], e[..., 2, 2] - e[..., 0, 0]))


def xi_from_boundary(d_shear, d_height, height, direction_rad=0.0) -> np.ndarray:
    """xi [deg] from cap kinematics alone (NGI ring stack: de_xx = 0).

    Bottom cap displaced by d_shear relative to the top cap, specimen height
    changed by d_height. With u_x = d (H - z) / H (bottom moves, top fixed),
    the compression-positive increments in the shear frame are
    de'_xz = +1/2 d_par / H, de'_zz = -d_height / H, de'_xx = 0, where d_par
    is d_shear projected on the shear direction, so
    xi = 1/2 atan2(d_par / H, -d_height / H): 45 deg at constant height,
    below 45 while contracting, above while dilating.

    Args:
        d_shear: (..., 2) float [m], bottom-cap displacement increment
            (dx, dy) in the lab frame, relative to the top cap.
        d_height: (...) float [m], height increment (positive = taller).
        height: (...) float [m], current specimen height H.
        direction_rad: float or array [rad], shear direction from +x.

    Returns:
        (...) float64 [deg].
    """
    d_shear = np.asarray(d_shear, dtype=np.float64)
    angle = np.asarray(direction_rad, dtype=np.float64)
    height = np.asarray(height, dtype=np.float64)
    d_parallel = d_shear[..., 0] * np.cos(angle) + d_shear[..., 1] * np.sin(angle)
    return np.degrees(0.5 * np.arctan2(d_parallel / height,
                                       -np.asarray(d_height, dtype=np.float64) / height))


def _unit(normal) -> np.ndarray:
    normal = np.asarray(normal, dtype=np.float64).reshape(-1, 3)
    return normal / np.linalg.norm(normal, axis=1, keepdims=True)


def fabric_tensor(normal, *, weight=None) -> np.ndarray:
    """Fabric tensor phi = <n (x) n> (model.md Formulas 10).

    With ``weight`` (e.g. normal-force magnitudes) it is the weighted mean
    sum w n (x) n / sum w, whose major axis (``principal_direction_deg``) is a
    mean contact-force orientation.

    Args:
        normal: (C, 3) float contact normals (normalised here; sign-free).
        weight: optional (C,) float, non-negative.

    Returns:
        (3, 3) float64 [-], symmetric, trace 1; zeros if there are no contacts.
    """
    n = _unit(normal)
    w = np.ones(len(n)) if weight is None else np.asarray(weight, dtype=np.float64).reshape(-1)
    total = w.sum()
    if total == 0.0:
        return np.zeros((3, 3))
    return np.einsum("c,ci,cj->ij", w, n, n) / total


def principal_direction_deg(tensor, direction_rad=0.0) -> np.ndarray:
    """Major axis of a tensor's x-z block [deg], rose convention.

    theta = 1/2 atan2(2 T_xz, T_xx - T_zz) in the shear frame, measured from
    +x towards +z and folded to [0, 180): vertical = 90 deg, horizontal = 0.
    For a fabric tensor it is the preferred contact-normal direction; for a
    compression-positive stress it is the sigma_1 axis, theta = 90 - psi.

    Args:
        tensor: (..., 3, 3) float.
        direction_rad: float or array [rad], shear direction from +x.

    Returns:
        (...) float64 [deg] in [0, 180).
    """
    t = to_shear_frame(tensor, direction_rad)
    theta = np.degrees(0.5 * np.arctan2(t[..., 0, 2] + t[..., 2, 0], t[..., 0, 0] - t[..., 2, 2]))
    return np.mod(theta, 180.0)


@dataclass(frozen=True)
class Rose:
    """Rose diagram of contact-normal orientation in the shear-frame x-z plane.

    theta from +x towards +z in [0, 180) (vertical = 90 deg); mirror to 360
    for plotting.

    Attributes:
        bin_deg: (K,) float64 [deg], bin centres.
        mean_force: (K,) float64 [N], mean normal force of the contacts in the
            bin; 0 for empty bins.
        density: (K,) float64 [-], fraction of the binned contacts in the bin
            (sums to 1 unless no contact was binned).
        count: (K,) int64, contacts per bin.
    """

    bin_deg: np.ndarray
    mean_force: np.ndarray
    density: np.ndarray
    count: np.ndarray


def rose_diagram(normal, normal_force, *, bin_width_deg: float = 10.0, direction_rad: float = 0.0,
                 plane: str = "project", planar_half_angle_deg: float = 10.0) -> Rose:
    """Bin contact normals by their orientation in the x-z plane of the shear frame.

    Normals are rotated into the shear frame, and theta = atan2(n_z, n_x) is
    folded to [0, 180) (model.md Formulas 10). ``plane="project"``
    projects every normal on the x-z plane (normals along y, with no x-z
    component, are skipped); ``plane="planar"`` keeps only near-planar
    contacts, |n_y| < sin(planar_half_angle_deg). Pass ball-ball contacts only
    if wall contacts should be excluded, as the papers usually do.

    Args:
        normal: (C, 3) float contact normals (normalised here; sign-free).
        normal_force: (C,) float [N], e.g. normal-force magnitudes.
        bin_width_deg: float [deg], must divide 180.
        direction_rad: float [rad], shear direction from +x.
        plane: "project" or "planar".
        planar_half_angle_deg: float [deg], out-of-plane tolerance for "planar".

    Returns:
        Rose with 180 / bin_width_deg bins.

    Raises:
        ValueError: on a bin width that does not divide 180 or an unknown plane.
    """
    if not bin_width_deg > 0.0 or abs(180.0 / bin_width_deg - round(180.0 / bin_width_deg)) > 1e-9:
        raise ValueError(f"bin_width_deg must be > 0 and divide 180, got {bin_width_deg}")
    if plane not in ("project", "planar"):
        raise ValueError(f"plane must be 'project' or 'planar', got {plane!r}")
    bin_count = int(round(180.0 / bin_width_deg))
    n = _unit(normal) @ rotation_to_shear_frame(direction_rad).T
    force = np.asarray(normal_force, dtype=np.float64).reshape(-1)
    if plane == "planar":
        keep = np.abs(n[:, 1]) < np.sin(np.radians(planar_half_angle_deg))
    else:
        keep = np.hypot(n[:, 0], n[:, 2]) > 0.0
    n, force = n[keep], force[keep]
    theta = np.mod(np.degrees(np.arctan2(n[:, 2], n[:, 0])), 180.0)
    index = np.floor((theta + _BIN_EDGE_TOLERANCE_DEG) / bin_width_deg).astype(np.int64) % bin_count
    count = np.bincount(index, minlength=bin_count)
    force_sum = np.bincount(index, weights=force, minlength=bin_count)
    mean_force = np.divide(force_sum, count, out=np.zeros(bin_count), where=count > 0)
    density = count / count.sum() if count.sum() else np.zeros(bin_count)
    return Rose(bin_deg=(np.arange(bin_count) + 0.5) * bin_width_deg,
                mean_force=mean_force, density=density, count=count)


def rose_principal_deg(rose: Rose) -> float:
    """Direction [deg] of the rose's mean-force anisotropy, rose convention.

    Least-squares fit over the non-empty bins of
    f(theta) = c0 + c1 cos 2 theta + c2 sin 2 theta, the 2D form
    f0 [1 + a cos 2(theta - theta_n)] of Rothenburg & Bathurst (1989)
    (model.md Formulas 10); returns theta_n = 1/2 atan2(c2, c1) folded to
    [0, 180), from +x towards +z (vertical = 90 deg). This is the paper's
    "orientation of average contact force". NaN with fewer than 3 non-empty bins.
    """
    filled = rose.count > 0
    if filled.sum() < 3:
        return float("nan")
    angle = np.radians(2.0 * rose.bin_deg[filled])
    design = np.column_stack([np.ones_like(angle), np.cos(angle), np.sin(angle)])
    (_, c1, c2), *_ = np.linalg.lstsq(design, rose.mean_force[filled], rcond=None)
    return float(np.mod(np.degrees(0.5 * np.arctan2(c2, c1)), 180.0))
