"""Uniformity of a sheared specimen, layer by layer (pure numpy).

The specimen between the caps is cut into ``LAYERS`` slabs of equal height
(``z_bottom`` to ``z_top``, both caps' current heights). Per slab:

- the mean displacement since the start of shear of the balls whose centres
  lie in it (ball-volume weighted), and the mean height of those centres,
  which is where that displacement is taken to act;
- the porosity: 1 - solid volume inside the slab / slab volume, with each
  ball cut exactly by the slab's planes (a spherical segment) and, when the
  contacts are given, the overlap lens of each ball-ball contact whose
  contact point is in the slab subtracted (as tdem.results.measure does in a sphere).

From the profile:

- uniform shear moves a point at height z by u(z) = u_b + (u_t - u_b) (z - z_b) / H,
  u_b and u_t the bottom and top caps' displacements since shear began;
- the slip at a cap is |u(layer next to it) - u(uniform at that layer's height)| / |u_t - u_b|;
- ``uniformity`` is the largest local shear strain |du| / dz between
  neighbouring points of the profile (the caps at z_b and z_t included as its
  end points) over the mean shear strain |u_t - u_b| / H: 1 for uniform
  shear, H / h for a slip band of thickness h between two points.

Layers with no ball centre in them are left out of the profile (NaN in the
per-layer outputs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Layers of equal height the specimen is cut into.
LAYERS = 10


def sphere_slab_volume(center_z, radius, z_low, z_high) -> np.ndarray:
    """Volume [m^3] of each sphere between the planes z = z_low and z = z_high.

    Closed form: the integral of pi (r^2 - t^2) dt over the part of
    [z_low - c, z_high - c] inside [-r, r], i.e. pi [r^2 t - t^3 / 3].

    Args:
        center_z: (N,) sphere centre heights [m]; radius: (N,) [m].
        z_low, z_high: scalars or arrays broadcasting against (N,) [m].
    """
    c = np.asarray(center_z, np.float64)
    r = np.asarray(radius, np.float64)
    low = np.clip(np.asarray(z_low, np.float64) - c, -r, r)
    high = np.clip(np.asarray(z_high, np.float64) - c, -r, r)

    def primitive(t):
        return np.pi * (r * r * t - t ** 3 / 3.0)

    return np.maximum(primitive(high) - primitive(low), 0.0)


def layer_edges(z_bottom: float, z_top: float, layers: int = LAYERS) -> np.ndarray:
    """(layers + 1,) slab boundaries [m] from the bottom cap to the top cap."""
    return np.linspace(float(z_bottom), float(z_top), layers + 1)


def layer_porosity(position, radius, z_bottom: float, z_top: float, area: float, *, layers: int = LAYERS,
                   contact_point=None, contact_overlap_volume=None) -> np.ndarray:
    """(layers,) porosity of each slab [-].

    Args:
        position: (N, 3) ball centres [m]; radius: (N,) [m].
        z_bottom, z_top: cap heights [m]; area: cross-section of the specimen [m^2].
        contact_point: (C, 3) ball-ball contact points [m] and contact_overlap_volume:
            (C,) their overlap lens volumes [m^3] (optional: overlaps subtracted where given).
    """
    position = np.asarray(position, np.float64).reshape(-1, 3)
    radius = np.asarray(radius, np.float64).reshape(-1)
    edges = layer_edges(z_bottom, z_top, layers)
    solid = np.array([sphere_slab_volume(position[:, 2], radius, lo, hi).sum()
                      for lo, hi in zip(edges[:-1], edges[1:])])
    if contact_point is not None and contact_overlap_volume is not None and len(contact_overlap_volume):
        z = np.asarray(contact_point, np.float64).reshape(-1, 3)[:, 2]
        index = np.clip(np.searchsorted(edges, z, side="right") - 1, 0, layers - 1)
        inside = (z >= edges[0]) & (z < edges[-1])
        solid -= np.bincount(index[inside], weights=np.asarray(contact_overlap_volume)[inside], minlength=layers)
    return 1.0 - solid / (area * np.diff(edges))


@dataclass(frozen=True)
class Profile:
    """The displacement profile of one record.

    displacement: (layers, 2) mean x-y displacement of each layer since shear began [m] (NaN: empty layer);
    height: (layers,) mean centre height of each layer's balls [m];
    slip_bottom, slip_top: [-]; uniformity: [-] (NaN when the caps have not moved apart in x-y).
    """

    displacement: np.ndarray
    height: np.ndarray
    slip_bottom: float
    slip_top: float
    uniformity: float


def layer_means(position, radius, displacement, z_bottom: float, z_top: float, layers: int = LAYERS):
    """Per slab (module docstring), ball-volume weighted: ((layers, 2) mean x-y displacement [m], (layers,)
    mean centre height [m], (layers,) summed r^3 [m^3]), NaN where no centre lies in a slab.

    Args:
        position: (N, 3) current ball centres [m]; radius: (N,) [m] (volume weights);
        displacement: (N, 2) or (N, 3) ball displacements since shear began [m] (x, y used);
        z_bottom, z_top: current cap heights [m].
    """
    position = np.asarray(position, np.float64).reshape(-1, 3)
    weight = np.asarray(radius, np.float64).reshape(-1) ** 3
    moved = np.asarray(displacement, np.float64).reshape(len(position), -1)[:, :2]
    edges = layer_edges(z_bottom, z_top, layers)
    index = np.clip(np.searchsorted(edges, position[:, 2], side="right") - 1, 0, layers - 1)
    total = np.bincount(index, weights=weight, minlength=layers)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_z = np.bincount(index, weights=weight * position[:, 2], minlength=layers) / total
        mean_u = np.stack([np.bincount(index, weights=weight * moved[:, k], minlength=layers) / total
                           for k in range(2)], axis=1)
    mean_z[total == 0] = np.nan
    mean_u[total == 0] = np.nan
    return mean_u, mean_z, total


def displacement_profile(position, radius, displacement, z_bottom: float, z_top: float, cap_bottom_displacement,
                         cap_top_displacement, *, layers: int = LAYERS) -> Profile:
    """Layer displacements, cap slips and uniformity (module docstring).

    Args:
        position: (N, 3) current ball centres [m]; radius: (N,) [m] (volume weights);
        displacement: (N, 2) or (N, 3) ball displacements since shear began [m] (x, y used);
        z_bottom, z_top: current cap heights [m];
        cap_bottom_displacement, cap_top_displacement: (2,) or (3,) cap displacements since
            shear began [m] (x, y used).
    """
    mean_u, mean_z, total = layer_means(position, radius, displacement, z_bottom, z_top, layers)
    u_b = np.asarray(cap_bottom_displacement, np.float64)[:2]
    u_t = np.asarray(cap_top_displacement, np.float64)[:2]
    height = float(z_top) - float(z_bottom)
    imposed = u_t - u_b
    magnitude = float(np.linalg.norm(imposed))
    nan = float("nan")
    if not (magnitude > 0.0 and height > 0.0):
        return Profile(mean_u, mean_z, nan, nan, nan)

    def uniform(z):
        return u_b + np.outer((z - float(z_bottom)) / height, imposed)

    filled = np.flatnonzero(total > 0)
    slip_bottom = slip_top = nan
    if len(filled):
        first, last = filled[0], filled[-1]
        slip_bottom = float(np.linalg.norm(mean_u[first] - uniform(mean_z[[first]])[0]) / magnitude)
        slip_top = float(np.linalg.norm(mean_u[last] - uniform(mean_z[[last]])[0]) / magnitude)
    z_points = np.concatenate([[float(z_bottom)], mean_z[filled], [float(z_top)]])
    u_points = np.vstack([u_b, mean_u[filled], u_t])
    dz = np.diff(z_points)
    du = np.linalg.norm(np.diff(u_points, axis=0), axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        local = np.where(dz > 0.0, du / dz, np.where(du > 0.0, np.inf, 0.0))
    uniformity = float(local.max() / (magnitude / height))
    return Profile(mean_u, mean_z, slip_bottom, slip_top, uniformity)
