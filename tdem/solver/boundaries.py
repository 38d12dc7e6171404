"""Boundaries of the simple shear test: planes (the caps), clump rings, smooth rings, the servo.

A boundary is a small object behind one protocol (taichi_elements' list of
boundary functions): it owns its device arrays (``views()`` names each dynamic
quantity for host code and checkpoints), evaluates its
contacts with ball i inside the step kernel's ball loop (``ball_contacts``, a
ti.func adding to the ball's force and torque, the history reset on contact
loss done once in tdem.solver.laws.evaluate), and reduces and moves itself after the
balls are integrated (``advance``, a ti.func whose loops become top-level
loops of the step kernel). Planes are always present; the ring slot holds
one of ``RING_KINDS``, chosen at compile time by the step kernel.

Rings (paper section 2): rigid clumps of pebbles, one per 1.16 mm of height,
free to translate in x-y, fixed in z and rotation, with no ring-ring contact.
A free ring moves only because the balls push its pebbles: the pebble forces are
gathered (deterministically, through the reverse contact list) into the ring
resultant, which drives the ring's x-y motion with the same local damping as
the balls; the pebbles then follow the ring rigidly. A ring that is not free is
kinematic: it moves at the x-y velocity the control prescribes for it (zero
while the stages hold the rings; tdem.apparatus.rings for driven rings in shear).

Servo (model.md Formulas 7): the top cap moves with
v = G (sigma_target - sigma), G = alpha A / (K N dt), K the summed normal
stiffness of its contacts and N the steps between updates (the cap keeps the
velocity that long, so the gain is divided by N to keep alpha's meaning);
with servo.integral_time T_i > 0 the error gains the integral term
(1 / T_i) * integral of (sigma_target - sigma) dt.
"""

import functools
import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from tdem.solver import laws
from tdem.solver.laws import BALL_FACET, BALL_PEBBLE
from tdem.solver.storage import (F1, I1, I2, MASS, P1, P2, R1, R2, RADIUS, REF, RINGS_FREE, V2, V3, View, X, vectors64,
                                 pos3, scalars, vectors)
from tdem.solver.storage import V as VEL
from tdem.solver.neighbors import ACTIVE as SLOT_ACTIVE
from tdem.solver.neighbors import FORCE as SLOT_FORCE
from tdem.solver.neighbors import OWNER as SLOT_OWNER
from tdem.solver.neighbors import SOURCE as SLOT_SOURCE

vec3 = ti.math.vec3
BLOCK = 64  # balls per block of a deterministic partial sum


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



# Leading indices of the packed boundary arrays.
SHEAR, ROLL, FORCE = range(3)  # per-contact vec3 tables (planes fv, smooth rings bv)
POINT, NORMAL = range(2)  # planes fg
POSITION, VELOCITY, LOAD = range(3)  # rings rv
RING, ACTIVE = range(2)  # smooth rings bi


@ti.func
def damped(load, velocity, alpha):
    """Cundall local damping applied component-wise (in the type of ``load``: a ball's real vectors, a
    ring's f64 ones)."""
    out = load
    for c in ti.static(range(3)):
        out[c] = load[c] - alpha * ti.abs(load[c]) * ti.math.sign(velocity[c])
    return out


@ti.func
def move_ring(rv: ti.template(), r: ti.i32, force: pos3, mass: ti.f64, free: ti.f64, drive: pos3, alpha: ti.f64,
              dt: ti.f64):
    """Ring r takes its load ``force`` and moves one step: x-y only, locally damped like a ball;
    while the rings are not free (``free`` 0) it moves at ``drive``'s x-y instead (zero: held)."""
    rv[r, LOAD] = force
    v = pos3(drive[0], drive[1], 0.0)
    if free > 0.5:
        v = rv[r, VELOCITY] + damped(pos3(force[0], force[1], 0.0), rv[r, VELOCITY], alpha) / mass * dt
        v[2] = 0.0
    rv[r, VELOCITY] = v
    rv[r, POSITION] += v * dt


MASKED_PLANES = 31  # planes 0..30 have a bit in Planes.near; any further plane is checked by every ball
EVERY_PLANE = -1  # a Planes.near entry with every bit set


class Planes:
    """Infinite planes (the caps and any listed facets), translating with the control's velocity.

    fg: (F, 2) vec3 f64 [POINT] current point [m], [NORMAL] unit normal into the domain.
    fv: (B, F, 3) vec3 of the real type [SHEAR], [ROLL] history, [FORCE] force on the ball [N];
    fa: (B, F) i32 1 while in contact. Piece 1 is the plane, piece 2 the ball,
    so the normal is the plane's; family BALL_FACET.
    near: (B,) i32, bit f set when ball i may touch plane f before the next neighbour rebuild
    (LIGGGHTS' wall neighbour list, as a bit mask): set at each rebuild for the planes within the
    skin (`mark_near_planes`), every bit when that cannot be vouched for (Simulation: a plane
    moved by the host, a restore, planes that travelled half the skin along their normals). A
    ball skips the planes whose bit is clear: they are out of its reach and it was not touching
    them, so their evaluation would change nothing.
    """

    name = "facets"

    def __init__(self, model, points: np.ndarray):
        b, f = model.ball_count, model.facet_count
        self.count = f
        self.fg = vectors64(f, 2)
        self.fv = vectors(b, f, 3)
        self.fa = scalars(ti.i32, b, f)
        self.near = scalars(ti.i32, b)
        self.near.fill(EVERY_PLANE)
        self.block_load = vectors64((b + BLOCK - 1) // BLOCK, f)
        self.load = vectors64(f)
        geometry = np.zeros((max(f, 1), 2, 3))
        geometry[:f, POINT] = np.asarray(points, np.float64).reshape(-1, 3)[:f]
        geometry[:f, NORMAL] = model.facet_normal
        self.fg.from_numpy(geometry)


    def views(self) -> dict:
        return {"facet_point": View(self.fg, POINT), "facet_shear": View(self.fv, SHEAR, per_ball=True),
                "facet_roll": View(self.fv, ROLL, per_ball=True), "facet_force": View(self.fv, FORCE, per_ball=True),
                "facet_active": View(self.fa, per_ball=True)}

    def ball_arrays(self) -> list:
        """(array, axis) of each array indexed by ball: moved with the balls (tdem.solver.reorder)."""
        return [(self.fv, 0), (self.fa, 0), (self.near, 0)]

    @staticmethod
    @ti.func
    def ball_contacts(law_key: ti.template(), params: R2, fg: P2, fv: V3, fa: I2, near: I1, facet_velocity: P1,
                      facet_count: ti.i32, dt: float, i: ti.i32, xi: pos3, vi: vec3, wi: vec3, ri: float,
                      mi: float, force: ti.template(), torque: ti.template()):
        mask = near[i]
        for f in range(facet_count):
            if f < MASKED_PLANES and (mask >> f) & 1 == 0:
                continue
            plane_normal = fg[f, NORMAL]
            overlap = ti.cast(ri - (xi - fg[f, POINT]).dot(plane_normal), float)
            normal = ti.cast(plane_normal, float)
            was_active = fa[i, f]
            if overlap > 0.0 or was_active == 1:
                arm = -(ri - 0.5 * overlap) * normal
                rel_velocity = vi + wi.cross(arm) - ti.cast(facet_velocity[f], float)
                r = laws.evaluate(ti.static(laws.family_laws(law_key)[BALL_FACET]), params, BALL_FACET, -1.0, ri, -1.0, mi, overlap, normal, rel_velocity, wi,
                                  0.5 * wi, fv[i, f, SHEAR], fv[i, f, ROLL], was_active, dt)
                fv[i, f, SHEAR] = r.shear_spring
                fv[i, f, ROLL] = r.roll_moment
                fa[i, f] = 1 if overlap > 0.0 else 0
                fv[i, f, FORCE] = r.force
                force += r.force
                torque += arm.cross(r.force) + r.moment

    @staticmethod
    @ti.func
    def advance(fg: P2, facet_velocity: P1, facet_count: ti.i32, dt: ti.f64):
        ti.loop_config(serialize=True)
        for f in range(facet_count):
            fg[f, POINT] += facet_velocity[f] * dt


@ti.kernel
def mark_near_planes(px: P2, ps: R2, fg: P2, fa: I2, near: I1, ball_count: ti.i32, facet_count: ti.i32,
                     skin: ti.f64):
    """Planes.near at a neighbour rebuild: the planes each ball touches or is within ``skin`` of
    (its gap to them below the skin), every plane past MASKED_PLANES besides."""
    for i in range(ball_count):
        mask = 0
        for f in range(ti.min(facet_count, MASKED_PLANES)):
            gap = (px[X, i] - fg[f, POINT]).dot(fg[f, NORMAL]) - ps[RADIUS, i]
            if gap < skin or fa[i, f] == 1:
                mask |= 1 << f
        near[i] = mask


@ti.kernel
def plane_loads(fv: V3, ball_count: ti.i32, facet_count: ti.i32, block_load: P2, load: P1):
    """load[f] = force the balls exert on plane f [N]: partial sums per block of balls, then over
    the blocks in order (deterministic, parallel)."""
    blocks = (ball_count + BLOCK - 1) // BLOCK
    for pair in range(blocks * facet_count):
        block = pair // facet_count
        f = pair % facet_count
        partial = pos3(0.0)
        for i in range(block * BLOCK, ti.min(ball_count, (block + 1) * BLOCK)):
            partial -= fv[i, f, FORCE]
        block_load[block, f] = partial
    for f in range(facet_count):
        total = pos3(0.0)
        for block in range(blocks):
            total += block_load[block, f]
        load[f] = total


@functools.cache
def cap_state_kernel(law_key: str):
    """The cap_state kernel of a law key, built once per process (the ball-facet law closed over: a
    compute graph takes no templates)."""
    law = laws.family_laws(law_key)[BALL_FACET]

    @ti.kernel
    def cap_state(fv: V3, fa: I2, fg: P2, ps: R2, params: R2, ball_count: ti.i32, cap: ti.i32, other_cap: ti.i32,
                  block_load: P2, grip_load: P2, grips: ti.i32, out: F1):
        """What the servo needs in one launch and one read-back.

        out[0] <- z force of the balls on plane `cap` [N]; out[1] <- the summed
        normal stiffness of its active contacts, each the kn of the ball-facet
        law (`params`: the active family table) [N/m]; out[2] <- the z distance
        from `other_cap` to `cap` [m]. Block partial sums, then in block order
        (deterministic). With ``grips`` = 1 the cap's grips' force and stiffness
        (CapGrips.load, summed by grip_loads just before) are added last.
        """
        blocks = (ball_count + BLOCK - 1) // BLOCK
        for block in range(blocks):
            load = ti.f64(0.0)
            stiffness = ti.f64(0.0)
            for i in range(block * BLOCK, ti.min(ball_count, (block + 1) * BLOCK)):
                if fa[i, cap] == 1:
                    load -= fv[i, cap, FORCE][2]
                    stiffness += ti.static(law.constants)(params, BALL_FACET, -1.0, ps[RADIUS, i], -1.0,
                                                          ps[MASS, i]).kn
            block_load[block, 0] = pos3(load, stiffness, 0.0)
        ti.loop_config(serialize=True)
        for _ in range(1):  # one serial task: its locals never cross a task boundary (SPIR-V backends)
            total_load = ti.f64(0.0)
            total_stiffness = ti.f64(0.0)
            for block in range(blocks):
                total_load += block_load[block, 0][0]
                total_stiffness += block_load[block, 0][1]
            if grips == 1:  # the force on the grips is the force on the cap
                total_load += grip_load[cap, 0][2]
                total_stiffness += grip_load[cap, 1][0]
            out[0] = total_load
            out[1] = total_stiffness
            out[2] = fg[cap, POINT][2] - fg[other_cap, POINT][2]

    return cap_state


class Rings:
    """What every ring kind holds: rv (R, 3) vec3 f64 [POSITION] centre [m], [VELOCITY] [m/s],
    [LOAD] the balls' resultant load [N]; and, for smooth rings only, per-ball contact arrays
    bv (B, 3) vec3 of the real type [SHEAR, ROLL, FORCE on the ball], bi (B, 2) i32 [RING, ACTIVE] and a block
    scratch (nb, R). A kind without rings keeps one-entry arrays (the step kernel's signature
    is the same for all)."""

    name = "rings"
    kind = 0  # RING_KINDS index

    def __init__(self, model, per_ball: bool = False):
        rings = model.rings
        count = rings.count if rings is not None else 0
        b = model.ball_count if per_ball else 0
        self.per_ball = per_ball
        self.rv = vectors64(count, 3)
        self.bv = vectors(b, 3)
        self.bi = scalars(ti.i32, b, 2)
        self.block = vectors64(((b + BLOCK - 1) // BLOCK) if b else 1, count)
        if rings is not None:
            centre = np.zeros((count, 3, 3))
            centre[:, POSITION, 2] = rings.z_center
            self.rv.from_numpy(centre)


    def views(self) -> dict:
        return {"ring_position": View(self.rv, POSITION), "ring_velocity": View(self.rv, VELOCITY)}

    def ball_arrays(self) -> list:
        """(array, axis) of each array indexed by ball (smooth rings' contacts; none for the others)."""
        return [(self.bv, 0), (self.bi, 0)] if self.per_ball else []


class NoRings(Rings):
    """No ring stack (scenes of listed balls and facets)."""

    kind = 0


    def views(self) -> dict:
        return {}


class PebbleRings(Rings):
    """Clumps of pebbles: the pebbles are particles of the neighbour list (family BALL_PEBBLE);
    the ring gathers their loads through the reverse list, moves in x-y and carries them along."""

    kind = 1

    @staticmethod
    @ti.func
    def advance(px: P2, pv: V2, rv: P2, sl: V2, rev: I2, pebble_offset: P1, ring_mass: R1, motion: F1,
                ball_count: ti.i32, ring_count: ti.i32, per_ring: ti.i32, control: F1, drive: P1, alpha: ti.f64,
                dt: ti.f64, serial: ti.template()):
        ti.loop_config(serialize=serial)
        for r in range(ring_count):
            force = pos3(0.0)
            for p in range(r * per_ring, (r + 1) * per_ring):
                q = ball_count + p
                for k in range(rev[q, 0]):
                    force += sl[rev[q, 1 + k], SLOT_FORCE]
            move_ring(rv, r, force, ring_mass[r], control[RINGS_FREE], drive[r], alpha, dt)
        max_displacement_sq = ti.f64(0.0)
        ti.loop_config(serialize=serial)
        for p in range(ring_count * per_ring):
            q = ball_count + p
            r = p // per_ring
            x = rv[r, POSITION] + pebble_offset[p]
            px[X, q] = x
            pv[VEL, q] = ti.cast(rv[r, VELOCITY], float)
            ti.atomic_max(max_displacement_sq, (x - px[REF, q]).norm_sqr())
        motion[0] = ti.max(motion[0], ti.sqrt(max_displacement_sq))


class SmoothRings(Rings):
    """Each ring's inner face an exact cylinder band of radius inner_radius.

    A ball meets the band that holds its centre's height (one ring contact per
    ball, so the faces of aligned rings are never counted twice); the law is
    the ball_pebble family with the face as a flat piece (Rbar = r_ball).
    Reactions are summed per (block of balls, ring), then per ring in block
    order (deterministic).
    """

    kind = 2

    def __init__(self, model):
        super().__init__(model, per_ball=True)
        whole = self.bi.to_numpy()
        whole[:, RING] = -1
        self.bi.from_numpy(whole)


    def views(self) -> dict:
        return {**super().views(), "ring_contact": View(self.bi, RING, per_ball=True),
                "ring_shear": View(self.bv, SHEAR, per_ball=True), "ring_roll": View(self.bv, ROLL, per_ball=True),
                "ring_active": View(self.bi, ACTIVE, per_ball=True),
                "ring_contact_force": View(self.bv, FORCE, per_ball=True)}

    @staticmethod
    @ti.func
    def ball_contacts(law_key: ti.template(), params: R2, rv: P2, bv: V2, bi: I2, ring_mass: R1, ring_count: ti.i32,
                      height: ti.f64, inner_radius: ti.f64, dt: float, i: ti.i32, xi: pos3, vi: vec3, wi: vec3,
                      ri: float, mi: float, force: ti.template(), torque: ti.template()):
        k = ti.max(0, ti.min(ring_count - 1, ti.cast(ti.floor(xi[2] / height), ti.i32)))
        if bi[i, RING] != k:  # moved to another ring: a new contact surface
            bi[i, RING] = k
            bv[i, SHEAR] = vec3(0.0)
            bv[i, ROLL] = vec3(0.0)
            bi[i, ACTIVE] = 0
            bv[i, FORCE] = vec3(0.0)
        planar = pos3(xi[0] - rv[k, POSITION][0], xi[1] - rv[k, POSITION][1], 0.0)
        rho = planar.norm()
        overlap = ti.cast(ri + rho - inner_radius, float)
        if rho <= 0.0:
            overlap = -1.0
        was_active = bi[i, ACTIVE]
        if overlap > 0.0 or was_active == 1:
            outward = ti.cast(planar / ti.max(rho, 1e-300), float)
            arm = (ri - 0.5 * overlap) * outward
            rel_velocity = vi + wi.cross(arm) - ti.cast(rv[k, VELOCITY], float)
            r = laws.evaluate(ti.static(laws.family_laws(law_key)[BALL_PEBBLE]), params, BALL_PEBBLE, -1.0, ri, ring_mass[k], mi, overlap, -outward, rel_velocity,
                              wi, 0.5 * wi, bv[i, SHEAR], bv[i, ROLL], was_active, dt)
            bv[i, SHEAR] = r.shear_spring
            bv[i, ROLL] = r.roll_moment
            bi[i, ACTIVE] = 1 if overlap > 0.0 else 0
            bv[i, FORCE] = r.force
            force += r.force
            torque += arm.cross(r.force) + r.moment

    @staticmethod
    @ti.func
    def pairs(ball_count: ti.i32, ring_count: ti.i32) -> ti.i32:
        """How many (block of balls, ring) partial sums ``block_sum`` makes."""
        return (ball_count + BLOCK - 1) // BLOCK * ring_count

    @staticmethod
    @ti.func
    def block_sum(bv: V2, bi: I2, block: P2, ball_count: ti.i32, ring_count: ti.i32, pair: ti.i32):
        """block[b, r] <- the load of block b's balls on ring r (``pair`` = b * ring_count + r)."""
        b = pair // ring_count
        r = pair % ring_count
        partial = pos3(0.0)
        for i in range(b * BLOCK, ti.min(ball_count, (b + 1) * BLOCK)):
            if bi[i, RING] == r:
                partial -= bv[i, FORCE]
        block[b, r] = partial

    @staticmethod
    @ti.func
    def move(rv: P2, block: P2, ring_mass: R1, ball_count: ti.i32, ring_count: ti.i32, control: F1, drive: P1,
             alpha: ti.f64, dt: ti.f64):
        """Each ring's load, its blocks' partial sums in block order, then its motion."""
        blocks = (ball_count + BLOCK - 1) // BLOCK
        for r in range(ring_count):
            force = pos3(0.0)
            for b in range(blocks):
                force += block[b, r]
            move_ring(rv, r, force, ring_mass[r], control[RINGS_FREE], drive[r], alpha, dt)


RING_KINDS = (NoRings, PebbleRings, SmoothRings)


class CapGrips:
    """Glued balls and ridge pebbles (tdem.apparatus.grips): kinematic particles of the neighbour list fixed to a cap.

    Like ring pebbles they are particles after the balls (indices grip_start ..
    grip_start + G - 1, after the ring pebbles), met through the listed
    contacts, here with the ball_facet family; they are never integrated: each
    step puts them at their cap's point plus their offset with the cap's
    velocity (plus the control's grip_shift of the cap: while the generate stage holds a
    cap's plane in front of its grips, so that no ball is caught between grips as it grows,
    the plane sits `thickness` into the specimen and the shift keeps the grips where they
    will be). ``load`` (F, 2) vec3 f64, summed by `grip_loads` when the servo or a record
    reads it: [0] the force of the balls on each facet's
    grips [N] (summed through the reverse list, deterministic), [1] x: the
    summed normal stiffness of its active grip contacts (the ball-facet law's
    kn) [N/m], for the servo, y: how many there are. A model
    without grips keeps one-entry arrays and a count of 0.
    """

    name = "grips"

    def __init__(self, model):
        self.load = vectors64(max(model.facet_count, 1), 2)

    def views(self) -> dict:
        return {"grip_load": View(self.load)}

    def ball_arrays(self) -> list:
        return []

    @staticmethod
    @ti.func
    def advance(px: P2, pv: V2, fg: P2, facet_velocity: P1, grip_shift: P1, grip_offset: P1, grip_cap: I1,
                motion: F1, grip_start: ti.i32, grip_count: ti.i32, serial: ti.template()):
        """Each grip to its cap's point plus its offset, with the cap's velocity. Their loads are not
        needed to move them (the caps move as the stages say): `grip_loads` sums them when asked."""
        max_displacement_sq = ti.f64(0.0)
        max_speed_sq = ti.f64(0.0)
        ti.loop_config(serialize=serial)
        for g in range(grip_count):
            q = grip_start + g
            f = grip_cap[g]
            x = fg[f, POINT] + grip_shift[f] + grip_offset[g]
            px[X, q] = x
            pv[VEL, q] = ti.cast(facet_velocity[f], float)
            ti.atomic_max(max_displacement_sq, (x - px[REF, q]).norm_sqr())
            ti.atomic_max(max_speed_sq, facet_velocity[f].norm_sqr())
        motion[0] = ti.max(motion[0], ti.sqrt(max_displacement_sq))
        motion[1] = ti.max(motion[1], ti.sqrt(max_speed_sq))


@functools.cache
def grip_loads_kernel(law_key: str):
    """The grip_loads kernel of a law key, built once per process (as cap_state_kernel)."""
    law = laws.family_laws(law_key)[BALL_FACET]

    @ti.kernel
    def grip_loads(ps: R2, params: R2, sl: V2, si: I2, rev: I2, grip_cap: I1, load: P2, grip_start: ti.i32,
                   grip_count: ti.i32, facet_count: ti.i32):
        """CapGrips.load from the last step's slot loads (launched by the servo's and the records' reads,
        not by every step): the force of the balls on each facet's grips, and the summed normal stiffness
        (the ball-facet law's kn) and number of their active contacts."""
        for f in range(facet_count):  # a few facets: one thread each, its grips in index order
            force = pos3(0.0)
            stiffness = ti.f64(0.0)
            contacts = ti.f64(0.0)
            for g in range(grip_count):
                if grip_cap[g] == f:
                    q = grip_start + g
                    for k in range(rev[q, 0]):
                        entry = rev[q, 1 + k]
                        slot = si[entry, SLOT_SOURCE]
                        i = si[slot, SLOT_OWNER]
                        force += sl[entry, SLOT_FORCE]
                        if si[slot, SLOT_ACTIVE] == 1:
                            stiffness += ti.static(law.constants)(params, BALL_FACET, ps[RADIUS, i], ps[RADIUS, q],
                                                                  ps[MASS, i], ps[MASS, q]).kn
                            contacts += 1.0
            load[f, 0] = force
            load[f, 1] = pos3(stiffness, contacts, 0.0)

    return grip_loads


def servo_velocity(target_stress: float, stress: float, area: float, stiffness: float, *, gain: float,
                   interval_steps: int, dt: float, max_velocity: float, integral: float = 0.0,
                   integral_time: float = 0.0) -> float:
    """Top-cap z velocity [m/s] (negative moves down, loading the specimen).

    ``integral`` is the time integral of the stress error (target - stress) [Pa s]; with
    ``integral_time`` T_i > 0 it adds integral / T_i to the error the gain acts on.
    """
    if stiffness <= 0.0:
        return -max_velocity if target_stress > stress else max_velocity
    g = gain * area / (stiffness * interval_steps * dt)
    error = target_stress - stress
    if integral_time > 0.0:
        error += integral / integral_time
    v = -g * error
    return float(max(-max_velocity, min(max_velocity, v)))


def servo_update(cfg, target_stress: float, stress: float, area: float, stiffness: float, integral: float,
                 dt: float) -> tuple[float, float]:
    """One servo update (a ServoConfig ``cfg``): the top cap's new z velocity [m/s] and the error
    integral carried to the next update [Pa s]."""

    def velocity(total: float) -> float:
        return servo_velocity(target_stress, stress, area, stiffness, gain=cfg.gain, interval_steps=cfg.every,
                              dt=dt, max_velocity=cfg.max_velocity, integral=total,
                              integral_time=cfg.integral_time)

    if cfg.integral_time > 0.0 and stiffness > 0.0:
        # The error holds for the next `every` steps. Summed only while the velocity limit does
        # not bind (conditional integration): a cap held at its limit winds up no sum.
        trial = integral + (target_stress - stress) * cfg.every * dt
        v = velocity(trial)
        if abs(v) < cfg.max_velocity:
            return v, trial
    return velocity(integral), integral


def boundaries_for(model, facet_points: np.ndarray) -> tuple:
    """The boundaries of a model, in the order the stepper visits them: planes, the ring slot, cap grips."""
    if model.rings is None:
        rings = NoRings(model)
    else:
        rings = (SmoothRings if model.rings.smooth else PebbleRings)(model)
    return Planes(model, facet_points), rings, CapGrips(model)
