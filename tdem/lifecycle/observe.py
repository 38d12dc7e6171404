"""From solver state to plain numpy: the one place sinks' data is read off the device.

`read_snapshot` copies what a record needs off the device (positions,
contacts with normals, points and forces); `measure_specimen` is a pure
function of that snapshot (and the previous one, for strain increments)
returning the quantities of the output contract.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tdem.apparatus import rings as ring_stack
from tdem.results import analysis, layers, measure
from tdem.apparatus.cell import cap_points as cell_points
from tdem.solver import periodic
from tdem.solver.simulation import Simulation


@dataclass
class Snapshot:
    """Host copy of one moment of a run.

    position, velocity, spin: (N, 3) balls; radius: (N,) [m].
    contact_i, contact_j: (C,) ball-ball pairs; contact_force: (C, 3) on ball j [N];
    contact_normal: (C, 3) unit i -> j; contact_point: (C, 3) [m].
    wall_ball: (W,) ball of each ball-pebble/ball-facet contact; wall_force: (W, 3) on the ball [N];
    wall_point: (W, 3) [m]; wall_kind: (W,) 0 pebble, 1 facet, 2 smooth ring (index in wall_index).
    facet_point: (F, 3) [m]; facet_load: (F, 3) force of the balls on each facet [N].
    ring_position: (R, 3) [m]; ring_force: (R, 3) each ring's force on the sand [N]
    (tdem.apparatus.rings.ring_force: x, y, radial push).
    grip_position: (G, 3), grip_radius: (G,) the caps' glued balls or ridge pebbles [m] (solid in the layers).
    In a periodic cell (tdem.apparatus.cell): facet_point holds the cell's bottom and top points,
    facet_load the forces sigma e_z A on them; unwrap (N, 3) what wrapping took off each ball's
    position [m]; cell_stress (3, 3) the cell's Love-Weber stress, its kinetic part (1/V) sum m v v
    in cell_kinetic_stress (compression positive) [Pa].
    """

    step: int
    time: float
    position: np.ndarray
    velocity: np.ndarray
    spin: np.ndarray
    radius: np.ndarray
    contact_i: np.ndarray
    contact_j: np.ndarray
    contact_force: np.ndarray
    contact_normal: np.ndarray
    contact_point: np.ndarray
    wall_ball: np.ndarray
    wall_force: np.ndarray
    wall_point: np.ndarray
    wall_kind: np.ndarray
    wall_index: np.ndarray
    facet_point: np.ndarray
    facet_load: np.ndarray
    ring_position: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    ring_force: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    grip_position: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    grip_radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    unwrap: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    cell_stress: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    cell_kinetic_stress: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))

    def unwrapped(self) -> np.ndarray:
        """(N, 3) ball centres with what a periodic cell's wrapping took off put back [m] (displacements
        are measured from these)."""
        return self.position + self.unwrap if len(self.unwrap) else self.position


def read_snapshot(sim: Simulation) -> Snapshot:
    """Copy the state a record needs to the host (active contacts only)."""
    m, s = sim.model, sim.state
    b = m.ball_count
    position_all = s.position.to_numpy()[: m.particle_count]
    position = position_all[:b]
    radius = s.radii()
    slots = s.slots
    rows, partner, index = s.live_pairs()
    force = slots.force.to_numpy()[index]
    branch = position_all[partner] - position[rows]
    if m.periodic:  # each pair's listed image (tdem.solver.periodic)
        edges = s.cell.edges()
        branch += periodic.image_shifts(slots.image.to_numpy()[index], edges)
    distance = np.linalg.norm(branch, axis=1)
    normal = branch / np.where(distance > 0, distance, 1.0)[:, None]
    overlap = radius[rows] + radius[partner] - distance
    point = position[rows] + (radius[rows] - 0.5 * overlap)[:, None] * normal
    is_ball = partner < b

    facet_active = s.facet_active.to_numpy()[:b] == 1
    f_rows, f_cols = np.nonzero(facet_active)
    facet_force = s.facet_force.to_numpy()[:b][f_rows, f_cols]
    facet_point = s.facet_point.to_numpy()[: m.facet_count]
    facet_normal = m.facet_normal[f_cols]
    gap = np.einsum("ij,ij->i", position[f_rows] - facet_point[f_cols], facet_normal)
    f_point = position[f_rows] - (0.5 * (radius[f_rows] + gap))[:, None] * facet_normal

    ring_count = m.rings.count if m.rings is not None else 0
    wall_partner = partner[~is_ball]
    grip_partner = wall_partner >= m.grip_start
    pebble_contact = ~grip_partner  # listed wall partners are ring pebbles or cap grips
    if m.grips is not None:
        wall_partner = np.where(grip_partner, m.grips.cap[np.clip(wall_partner - m.grip_start, 0, None)],
                                wall_partner)
    r_rows = ring_of = np.zeros(0, np.int64)
    r_force = r_point = np.zeros((0, 3))
    if m.rings is not None and m.rings.smooth:
        r_rows = np.flatnonzero(s.ring_active.to_numpy()[:b] == 1)
        r_force = s.ring_contact_force.to_numpy()[:b][r_rows]
        ring_xy = s.ring_position.to_numpy()[:ring_count, :2]
        ring_of = s.ring_contact.to_numpy()[:b][r_rows]
        planar = position[r_rows, :2] - ring_xy[ring_of]
        outward = planar / np.linalg.norm(planar, axis=1, keepdims=True)
        r_point = position[r_rows].copy()
        r_point[:, :2] = ring_xy[ring_of] + m.rings.inner_radius * outward
    ring_position = s.ring_position.to_numpy()[:ring_count] if m.rings is not None else np.zeros((0, 3))
    wall_point = point[~is_ball]
    if m.rings is not None and m.rings.smooth:
        ring_force = ring_stack.ring_force(ring_count, ring_of, r_point, r_force, ring_position)
    elif m.rings is not None:  # a pebble is piece 2 of its contact: the ball receives -F
        pebble_ring = m.rings.pebble_ring[wall_partner[pebble_contact] - b]
        ring_force = ring_stack.ring_force(ring_count, pebble_ring, wall_point[pebble_contact],
                                           -force[~is_ball][pebble_contact], ring_position)
    else:
        ring_force = np.zeros((0, 3))
    cell = {}
    if m.periodic:
        volume = float(edges[0] * edges[1] * edges[4])
        velocity = s.velocity.to_numpy()[:b]
        kinetic = np.einsum("n,ni,nj->ij", s.mass.to_numpy()[:b], velocity, velocity) / volume
        contact = np.einsum("ci,cj->ij", force, branch) / volume
        stress = 0.5 * (contact + contact.T) + kinetic
        facet_point = cell_points(edges)
        area = float(edges[0] * edges[1])
        cell = dict(unwrap=periodic.unwrap_offsets(s.ball_unwrap.to_numpy()[:b], edges), cell_stress=stress,
                    cell_kinetic_stress=kinetic,
                    facet_load=np.array([-stress[:, 2] * area, stress[:, 2] * area]))
    return Snapshot(
        step=s.step, time=sim.time,
        position=position, velocity=s.velocity.to_numpy()[:b], spin=s.spin.to_numpy()[:b], radius=radius[:b],
        contact_i=rows[is_ball], contact_j=partner[is_ball], contact_force=force[is_ball],
        contact_normal=normal[is_ball], contact_point=point[is_ball],
        # A pebble is piece 2 of its contact: the ball receives -F.
        wall_ball=np.concatenate([rows[~is_ball], f_rows, r_rows]),
        wall_force=np.vstack([-force[~is_ball], facet_force, r_force]),
        wall_point=np.vstack([wall_point, f_point, r_point]),
        # A cap grip's contact is a facet contact (kind 1) of the grip's cap.
        wall_kind=np.concatenate([np.where(grip_partner, 1, 0).astype(np.int8), np.ones(len(f_rows), np.int8),
                                  np.full(len(r_rows), 2, np.int8)]),
        wall_index=np.concatenate([wall_partner, f_cols, ring_of]),
        facet_point=facet_point, facet_load=cell.pop("facet_load", None) if cell else sim.facet_loads(),
        ring_position=ring_position, ring_force=ring_force,
        grip_position=position_all[m.grip_start:m.grip_start + m.grip_count],
        grip_radius=radius[m.grip_start:m.grip_start + m.grip_count],
        **cell,
    )


@dataclass(frozen=True)
class SpecimenMeasurement:
    """One row of /series for a specimen run (docs/reference/results-file.md)."""

    values: dict[str, float]
    measure_stress: np.ndarray  # (5, 3, 3) compression positive [Pa]
    # layer_displacement (10, 2) [m], layer_porosity (10,) [-] (tdem.results.layers)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


def measure_specimen(snap: Snapshot, previous: Snapshot | None, *, area: float, specimen_radius: float,
                     cap_bottom: int, cap_top: int, bottom_start: np.ndarray, height_reference: float | None,
                     direction_rad: float, signed: bool, shear_start_position: np.ndarray | None = None,
                     top_start: np.ndarray | None = None) -> SpecimenMeasurement:
    """Cap stresses, strains, measurement-sphere quantities and layer diagnostics of one snapshot.

    bottom_start: (3,) bottom-cap point when shear began (zero before shear);
    shear_start_position: (N, 3) ball centres when shear began, None before shear (the layer
    displacements, slips and uniformity are then NaN); top_start: (3,) top-cap point then;
    height_reference: H0 at the end of consolidation, or None before it;
    signed: shear strain/stress projected on the shear direction (monotonic,
    cyclic) rather than their magnitude (bidirectional paths).
    """
    bottom = snap.facet_point[cap_bottom]
    top = snap.facet_point[cap_top]
    height = float(top[2] - bottom[2])

    # Uniformity: ten layers of equal height between the caps.
    distance = np.linalg.norm(snap.position[snap.contact_j] - snap.position[snap.contact_i], axis=1)
    lens = measure.contact_overlap_volume(snap.radius[snap.contact_i], snap.radius[snap.contact_j], distance)
    solid_position = np.vstack([snap.position, snap.grip_position]) if len(snap.grip_radius) else snap.position
    solid_radius = np.concatenate([snap.radius, snap.grip_radius]) if len(snap.grip_radius) else snap.radius
    layer_porosity = layers.layer_porosity(solid_position, solid_radius, bottom[2], top[2], area,
                                           contact_point=snap.contact_point, contact_overlap_volume=lens)
    profile = None
    if shear_start_position is not None and len(shear_start_position) == len(snap.position):
        top_moved = top - (top_start if top_start is not None else top)
        profile = layers.displacement_profile(snap.position, snap.radius, snap.position - shear_start_position,
                                              bottom[2], top[2], bottom - bottom_start, top_moved)

    sphere_radius = measure.measurement_sphere_radius(height)
    centres = measure.five_sphere_centers(specimen_radius, height, z_bottom=float(bottom[2]))
    centres[:, :2] += 0.5 * (bottom[:2])  # spheres follow the specimen's mid-height shift
    if previous is not None and previous.time < snap.time and len(previous.position) == len(snap.position):
        rate_velocity = (snap.position - previous.position) / (snap.time - previous.time)
    else:
        rate_velocity = snap.velocity
    results = [measure.measure_sphere(c, sphere_radius, snap.position, snap.radius, rate_velocity,
                                      snap.contact_i, snap.contact_j, snap.contact_force, snap.contact_point,
                                      snap.wall_ball, snap.wall_force, snap.wall_point) for c in centres]
    stress = np.array([r.stress for r in results])
    values = _row(snap, previous, cap_bottom=cap_bottom, cap_top=cap_top, bottom_start=bottom_start,
                  tau=-snap.facet_load[cap_bottom][:2] / area,  # the soil resists the cap's drag
                  tau_top=snap.facet_load[cap_top][:2] / area,  # ... and drags the top cap along
                  vertical=float(snap.facet_load[cap_top][2] / area), height_reference=height_reference,
                  direction_rad=direction_rad, signed=signed, stress=stress.mean(axis=0),
                  strain_rate=np.mean([r.strain_rate for r in results], axis=0),
                  porosity=float(np.mean([r.porosity for r in results])),
                  coordination_number=float(np.mean([r.coordination_number for r in results])), profile=profile)
    arrays = {"layer_displacement": profile.displacement if profile else np.full((layers.LAYERS, 2), np.nan),
              "layer_porosity": layer_porosity, "ring_force": snap.ring_force}
    return SpecimenMeasurement(values=values, measure_stress=stress, arrays=arrays)


def _row(snap: Snapshot, previous: Snapshot | None, *, cap_bottom: int, cap_top: int, bottom_start: np.ndarray,
         tau: np.ndarray, tau_top: np.ndarray, vertical: float, height_reference: float | None, direction_rad: float,
         signed: bool, stress: np.ndarray, strain_rate: np.ndarray, porosity: float, coordination_number: float,
         profile) -> dict[str, float]:
    """One /series row from the caps' points and loads (the apparatus's or a periodic cell's), the
    stress tensor and strain rate inside (compression positive; tension positive) and the layer profile."""
    bottom, top = snap.facet_point[cap_bottom], snap.facet_point[cap_top]
    height = float(top[2] - bottom[2])
    displacement = (bottom - bottom_start)[:2]
    direction = np.array([np.cos(direction_rad), np.sin(direction_rad)])
    if signed:
        gamma, shear = float(displacement @ direction / height), float(tau @ direction)
        shear_top = float(tau_top @ direction)
    else:
        gamma, shear = float(np.linalg.norm(displacement) / height), float(np.linalg.norm(tau))
        shear_top = float(np.linalg.norm(tau_top))
    nan = float("nan")
    principal = analysis.principal_stresses(stress).values
    normal_force = np.abs(np.einsum("ij,ij->i", snap.contact_force, snap.contact_normal))
    rose = analysis.rose_diagram(snap.contact_normal, normal_force, direction_rad=direction_rad)
    xi_boundary = nan
    if previous is not None and previous.step < snap.step:
        d_shear = (bottom - previous.facet_point[cap_bottom])[:2]
        d_height = height - float(previous.facet_point[cap_top][2] - previous.facet_point[cap_bottom][2])
        if np.any(d_shear) or d_height:
            xi_boundary = float(analysis.xi_from_boundary(d_shear, d_height, height, direction_rad))
    return {
        "time": snap.time, "step": snap.step,
        "shear_strain": gamma, "shear_strain_x": float(displacement[0] / height),
        "shear_strain_y": float(displacement[1] / height),
        "vertical_stress": vertical, "shear_stress": shear,
        "shear_stress_x": float(tau[0]), "shear_stress_y": float(tau[1]),
        "stress_ratio": shear / vertical if vertical > 0 else nan,
        "volumetric_strain": -(height - height_reference) / height_reference if height_reference else nan,
        "height": height,
        "porosity": porosity,
        "coordination_number": coordination_number,
        "psi_deg": float(analysis.psi_deg(stress, direction_rad)),
        "xi_deg": float(analysis.xi_deg(strain_rate, direction_rad)) if np.any(strain_rate) else nan,
        # Beyond the contract: principal stresses (paper Fig. 14), xi from the
        # caps alone, and the orientation of the mean contact force (Fig. 12).
        "sigma_1": float(principal[0]), "sigma_2": float(principal[1]), "sigma_3": float(principal[2]),
        "xi_boundary_deg": xi_boundary,
        "force_orientation_deg": analysis.rose_principal_deg(rose),
        # Each cap's shear stress, the slip at each cap, uniformity (tdem.results.layers).
        "shear_stress_top": shear_top, "shear_stress_bottom": shear,
        "slip_bottom": profile.slip_bottom if profile else nan, "slip_top": profile.slip_top if profile else nan,
        "uniformity": profile.uniformity if profile else nan,
    }

def measure_cell(snap: Snapshot, previous: Snapshot | None, *, area: float, bottom_start: np.ndarray,
                 height_reference: float | None, direction_rad: float, signed: bool,
                 shear_start_position: np.ndarray | None = None) -> SpecimenMeasurement:
    """measure_specimen's quantities for a periodic cell (tdem.apparatus.cell), from the whole cell.

    The stresses are the cell's Love-Weber average with its kinetic part; porosity, coordination
    number (contacts per ball, 2 C / N) and the strain rate (best fit of the balls' velocities,
    wrapped positions in the affine field) are the whole cell's, so measure_stress holds one
    region. The layer profile takes each ball's unwrapped position (its displacement since shear
    began across the boundaries) against the cell's own frame, the bottom images still and the top
    ones moved by the third edge's change.
    """
    bottom, top = snap.facet_point[0], snap.facet_point[1]
    height = float(top[2])
    stress = snap.cell_stress
    position = snap.unwrapped()
    # Branch lengths from the contact points (a pair's image is in its point): |point - x_i| = r_i - overlap / 2.
    arm = np.linalg.norm(snap.contact_point - snap.position[snap.contact_i], axis=1)
    distance = snap.radius[snap.contact_j] - snap.radius[snap.contact_i] + 2.0 * arm
    lens = measure.contact_overlap_volume(snap.radius[snap.contact_i], snap.radius[snap.contact_j], distance)
    solid = 4.0 / 3.0 * np.pi * float(np.sum(snap.radius**3)) - float(np.sum(lens))
    # The slabs see each ball and contact with its images above and below (the part past the top is
    # inside the bottom slab).
    lift = np.array([0.0, 0.0, height])
    layer_porosity = layers.layer_porosity(
        np.vstack([snap.position - lift, snap.position, snap.position + lift]), np.tile(snap.radius, 3), 0.0, height,
        area, contact_point=np.vstack([snap.contact_point - lift, snap.contact_point, snap.contact_point + lift]),
        contact_overlap_volume=np.tile(lens, 3))
    profile = None
    if shear_start_position is not None and len(shear_start_position) == len(position):
        profile = layers.displacement_profile(position, snap.radius, position - shear_start_position, 0.0, height,
                                              np.zeros(2), -(bottom - bottom_start)[:2])
    # The lab velocity: each ball's own plus the affine field's (the cell's rate since the last record).
    if previous is not None and previous.time < snap.time and len(previous.position) == len(snap.position):
        rate_velocity = (position - previous.unwrapped()) / (snap.time - previous.time)
    else:
        rate_velocity = snap.velocity
    ball_count = len(snap.position)
    values = _row(snap, previous, cap_bottom=0, cap_top=1, bottom_start=bottom_start, tau=stress[:2, 2],
                  tau_top=stress[:2, 2], vertical=float(stress[2, 2]), height_reference=height_reference,
                  direction_rad=direction_rad, signed=signed, stress=stress,
                  strain_rate=measure.strain_rate(position, rate_velocity), porosity=1.0 - solid / (area * height),
                  coordination_number=2.0 * len(snap.contact_i) / ball_count if ball_count else 0.0, profile=profile)
    arrays = {"layer_displacement": profile.displacement if profile else np.full((layers.LAYERS, 2), np.nan),
              "layer_porosity": layer_porosity}  # no rings: no ring_force
    return SpecimenMeasurement(values=values, measure_stress=stress[None], arrays=arrays)
