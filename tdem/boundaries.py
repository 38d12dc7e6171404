"""Boundaries of the simple shear test: clump rings and the top-cap servo.

Rings (paper section 2): rigid clumps of pebbles, one per 1.16 mm of height,
free to translate in x-y, fixed in z and rotation, with no ring-ring contact.
A ring moves only because the balls push its pebbles: the pebble forces are
gathered (deterministically, through the reverse contact list) into the ring
resultant, which drives the ring's x-y motion with the same local damping as
the balls; the pebbles then follow the ring rigidly.

Servo (pfc_formulas.md section 7): the top cap moves with
v = G (sigma_target - sigma), G = alpha A / (K N dt), K the summed normal
stiffness of its contacts and N the steps between updates (the cap keeps the
velocity that long, so the gain is divided by N to keep alpha's meaning).
"""

import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from . import laws
from .integrate import BLOCK, damped
from .neighbors import F1, I1, I2, V1, V2

vec3 = ti.math.vec3
F2 = ti.types.ndarray(dtype=ti.f64, ndim=2)


@dataclass(frozen=True)
class RingGeometry:
    """Static description of the ring stack.

    inner_radius [m]: radius of the specimen face of every ring.
    height [m]; z_center: (R,) f64 mid-height of each ring [m];
    mass: (R,) f64 [kg]; pebble_radius [m]; pebble_offset: (Q, 3) f64 pebble
    centres relative to their ring centre; pebble_ring: (Q,) i32;
    smooth: exact cylinder-band faces instead of pebbles (Q = 0).
    """

    inner_radius: float
    height: float
    z_center: np.ndarray
    mass: np.ndarray
    pebble_radius: float
    pebble_offset: np.ndarray
    pebble_ring: np.ndarray
    smooth: bool = False

    @property
    def count(self) -> int:
        return len(self.z_center)


def ring_stack(inner_radius: float, cover_height: float, *, height: float, thickness: float, density: float,
               pebble_radius: float, pebble_spacing: float, smooth: bool = False) -> RingGeometry:
    """Rings of `height` stacked from z = 0 until `cover_height` is covered.

    One row of pebbles per ring at mid-height, centred at inner_radius +
    pebble_radius so that their inner surface is the specimen face; a pebble
    radius of half the ring height makes adjacent rows touch, and a spacing of
    one pebble radius (default) makes neighbours overlap by half, so no ball
    smaller than a pebble can slip between pebbles or rings.
    """
    count = int(math.ceil(cover_height / height - 1e-9))
    z_center = (np.arange(count) + 0.5) * height
    r_p = pebble_radius or 0.5 * height
    spacing = pebble_spacing or r_p
    circle = inner_radius + r_p
    per_ring = int(math.ceil(2.0 * math.pi * circle / spacing))
    angle = 2.0 * math.pi * np.arange(per_ring) / per_ring
    ring_offset = np.stack([circle * np.cos(angle), circle * np.sin(angle), np.zeros(per_ring)], axis=1)
    r_mid = inner_radius + 0.5 * thickness
    mass = np.full(count, density * 2.0 * math.pi * r_mid * thickness * height)
    if smooth:  # exact cylinder bands: no pebbles
        per_ring = 0
        ring_offset = np.zeros((0, 3))
    return RingGeometry(
        inner_radius=inner_radius, height=height, z_center=z_center, mass=mass, pebble_radius=r_p,
        pebble_offset=np.tile(ring_offset, (count, 1)),
        pebble_ring=np.repeat(np.arange(count, dtype=np.int32), per_ring), smooth=smooth,
    )


@ti.func
def ring_velocity_step(force: vec3, velocity: vec3, mass: ti.f64, free: ti.i32, alpha: ti.f64, dt: ti.f64) -> vec3:
    """Next ring velocity: x-y only, locally damped like a ball; zero while the rings are held."""
    v = vec3(0.0)
    if free == 1:
        v = velocity + damped(vec3(force[0], force[1], 0.0), velocity, alpha) / mass * dt
        v[2] = 0.0
    return v


@ti.kernel
def advance_rings(position: V1, velocity: V1, partner_force: V2, reverse_count: I1, reverse_slot: I2,
                  ball_count: ti.i32, ring_count: ti.i32, pebbles_per_ring: ti.i32, pebble_offset: V1,
                  ring_position: V1, ring_velocity: V1, ring_mass: F1, ring_force: V1, rings_free: ti.i32,
                  alpha: ti.f64, dt: ti.f64, reference_position: V1, motion: F1):
    """Gather pebble loads into ring resultants, move free rings in x-y, carry the pebbles along."""
    slots = partner_force.shape[1]
    for r in range(ring_count):
        force = vec3(0.0)
        for p in range(r * pebbles_per_ring, (r + 1) * pebbles_per_ring):
            q = ball_count + p
            for m in range(reverse_count[q]):
                s = reverse_slot[q, m]
                force += partner_force[s // slots, s % slots]
        ring_force[r] = force
        v = ring_velocity_step(force, ring_velocity[r], ring_mass[r], rings_free, alpha, dt)
        ring_velocity[r] = v
        ring_position[r] += v * dt
    pebble_count = ring_count * pebbles_per_ring
    max_displacement_sq = 0.0
    for p in range(pebble_count):
        q = ball_count + p
        r = p // pebbles_per_ring
        x = ring_position[r] + pebble_offset[p]
        position[q] = x
        velocity[q] = ring_velocity[r]
        ti.atomic_max(max_displacement_sq, (x - reference_position[q]).norm_sqr())
    motion[0] = ti.max(motion[0], ti.sqrt(max_displacement_sq))


@ti.kernel
def cap_state(facet_force: V2, facet_active: I2, radius: F1, ball_count: ti.i32, cap: ti.i32,
              other_cap: ti.i32, emod: ti.f64, facet_point: V1, out: F1):
    """What the servo needs in one launch and one read-back.

    out[0] <- z force of the balls on facet `cap` [N]; out[1] <- the summed
    normal stiffness of its active contacts, pi E r each [N/m]; out[2] <- the
    z distance from `other_cap` to `cap` [m]. Summed in ball order (deterministic).
    """
    load = 0.0
    stiffness = 0.0
    ti.loop_config(serialize=True)
    for i in range(ball_count):
        if facet_active[i, cap] == 1:
            load -= facet_force[i, cap][2]
            stiffness += math.pi * emod * radius[i]
    out[0] = load
    out[1] = stiffness
    out[2] = facet_point[cap][2] - facet_point[other_cap][2]


def servo_velocity(target_stress: float, stress: float, area: float, stiffness: float, *, gain: float,
                   interval_steps: int, dt: float, max_velocity: float) -> float:
    """Top-cap z velocity [m/s] (negative moves down, loading the specimen)."""
    if stiffness <= 0.0:
        return -max_velocity if target_stress > stress else max_velocity
    g = gain * area / (stiffness * interval_steps * dt)
    v = -g * (target_stress - stress)
    return float(max(-max_velocity, min(max_velocity, v)))


@ti.kernel
def smooth_ring_step(position: V1, velocity: V1, spin: V1, radius: F1, mass: F1, family_params: F2,
                     family: ti.i32, ball_count: ti.i32, ring_count: ti.i32, ring_height: ti.f64,
                     inner_radius: ti.f64, ring_position: V1, ring_velocity: V1, ring_mass: F1, ring_force: V1,
                     contact_ring: I1, contact_shear: V1, contact_roll: V1, contact_active: I1, contact_force: V1,
                     ball_force: V1, ball_torque: V1, block_force: V2, rings_free: ti.i32, alpha: ti.f64,
                     dt: ti.f64):
    """Smooth rings: each ring's inner face is an exact cylinder band of radius inner_radius.

    A ball meets the band that holds its centre's height (one ring contact per
    ball, so the faces of aligned rings are never counted twice); the law is
    the ball_pebble family with the face as a flat piece (Rbar = r_ball).
    Reactions are summed per (block of balls, ring), then per ring in block
    order (deterministic), and drive the rings as in advance_rings.
    """
    for i in range(ball_count):
        x = position[i]
        ri = radius[i]
        k = ti.max(0, ti.min(ring_count - 1, ti.cast(ti.floor(x[2] / ring_height), ti.i32)))
        if contact_ring[i] != k:  # moved to another ring: a new contact surface
            contact_ring[i] = k
            contact_shear[i] = vec3(0.0)
            contact_roll[i] = vec3(0.0)
            contact_active[i] = 0
            contact_force[i] = vec3(0.0)
        planar = vec3(x[0] - ring_position[k][0], x[1] - ring_position[k][1], 0.0)
        rho = planar.norm()
        overlap = ri + rho - inner_radius
        if overlap > 0.0 and rho > 0.0:
            outward = planar / rho
            normal = -outward  # piece 1 the ring face, piece 2 the ball
            c = laws.rrlinear_constants(family_params, family, -1.0, ri, ring_mass[k], mass[i])
            arm = (ri - 0.5 * overlap) * outward
            rel_velocity = velocity[i] + spin[i].cross(arm) - ring_velocity[k]
            res = laws.rrlinear(c, overlap, normal, rel_velocity, spin[i], 0.5 * spin[i], contact_shear[i],
                                contact_roll[i], contact_active[i], dt)
            contact_shear[i] = res.shear_spring
            contact_roll[i] = res.roll_moment
            contact_active[i] = 1
            contact_force[i] = res.force
            ball_force[i] += res.force
            ball_torque[i] += arm.cross(res.force) + res.moment
        elif contact_active[i] == 1:
            contact_shear[i] = vec3(0.0)
            contact_roll[i] = vec3(0.0)
            contact_active[i] = 0
            contact_force[i] = vec3(0.0)
    # Reactions: partial sums per (block of balls, ring), then per ring in
    # block order, so the result does not depend on thread scheduling.
    block_count = (ball_count + BLOCK - 1) // BLOCK
    for pair in range(block_count * ring_count):
        block = pair // ring_count
        r = pair % ring_count
        partial = vec3(0.0)
        for i in range(block * BLOCK, ti.min(ball_count, (block + 1) * BLOCK)):
            if contact_ring[i] == r:
                partial -= contact_force[i]
        block_force[block, r] = partial
    for r in range(ring_count):
        force = vec3(0.0)
        for block in range((ball_count + BLOCK - 1) // BLOCK):
            force += block_force[block, r]
        ring_force[r] = force
        v = ring_velocity_step(force, ring_velocity[r], ring_mass[r], rings_free, alpha, dt)
        ring_velocity[r] = v
        ring_position[r] += v * dt
