"""Gather contact loads per ball and advance it one step.

Centred-difference (leapfrog) integration as PFC's law of motion
(model.md Formulas 4): v(t+dt/2) = v(t-dt/2) + (F(t)/m + g) dt,
x(t+dt) = x(t) + v(t+dt/2) dt, with the same update for spin using
I = 2/5 m r^2. Velocities held in the state are the mid-step ones, which is
also what the contact law uses for the displacement increment.

Local damping (section 3): F_d = -alpha |F| sign(v) per degree of freedom,
gravity included in F, v the last mid-step velocity.
"""


import taichi as ti

from tdem.solver import periodic
from tdem.solver.boundaries import damped
from tdem.solver.storage import (GRAVITY, BALL_FORCE, BALL_TORQUE, F1, I2, INERTIA, MASS, NET_FORCE, P2, R2, RADIUS,
                                 REF, V2, W, X)
from tdem.solver.storage import V as VEL
from tdem.solver.neighbors import FORCE, TORQUE

vec3 = ti.math.vec3


@ti.func
def gather_and_integrate(cell_kind: ti.template(), px: P2, pv: V2, ps: R2, sl: V2, rev: I2, motion: F1,
                         control: F1, ball_count: ti.i32, alpha: float, dt: ti.f64):
    """Every ball's ``gather_ball``, one parallel loop.

    motion[0] <- max displacement since the last rebuild [m] (rebuild trigger),
    motion[1] <- max speed [m/s] seen since it was last reset.
    """
    # Kernel-scope maxima: Taichi keeps a thread-local copy per worker (no
    # contended atomics), and a max does not depend on order.
    max_displacement_sq = ti.f64(0.0)
    max_speed_sq = ti.f64(0.0)
    for j in range(ball_count):
        displacement_sq, speed_sq = gather_ball(cell_kind, px, pv, ps, sl, rev, control, alpha, dt, j)
        ti.atomic_max(max_displacement_sq, displacement_sq)
        ti.atomic_max(max_speed_sq, speed_sq)
    motion[0] = ti.max(motion[0], ti.sqrt(max_displacement_sq))
    motion[1] = ti.max(motion[1], ti.sqrt(max_speed_sq))


@ti.func
def gather_ball(cell_kind: ti.template(), px: P2, pv: V2, ps: R2, sl: V2, rev: I2, control: F1, alpha: float,
                dt: ti.f64, j: ti.i32):
    """Sum ball j's loads in a fixed order (own sums, then its load entries: its slots ascending), then
    integrate it; return its squared displacement since the last rebuild and squared speed.

    In a periodic cell (``cell_kind``) v is the velocity relative to the cell's affine field, which
    carries the ball along too (tdem.solver.periodic): damping acts on v alone. Loads and velocities
    are of the real type, positions f64: x += v dt in f64.

    pv[NET_FORCE, j] <- undamped resultant incl. gravity [N] (unbalanced-force measures).
    """
    gravity = vec3(control[GRAVITY], control[GRAVITY + 1], control[GRAVITY + 2])
    force = pv[BALL_FORCE, j]
    torque = pv[BALL_TORQUE, j]
    for k in range(rev[j, 0]):
        entry = rev[j, 1 + k]
        force += sl[entry, FORCE]
        torque += sl[entry, TORQUE]
    mass = ps[MASS, j]
    force += mass * gravity
    pv[NET_FORCE, j] = force
    v = pv[VEL, j] + damped(force, pv[VEL, j], alpha) / mass * dt
    w = pv[W, j] + damped(torque, pv[W, j], alpha) / ps[INERTIA, j] * dt
    x = px[X, j] + v * dt
    if ti.static(cell_kind):
        x += periodic.affine_velocity(control, px[X, j][2]) * dt
    pv[VEL, j] = ti.cast(v, float)
    pv[W, j] = ti.cast(w, float)
    px[X, j] = x
    return (x - px[REF, j]).norm_sqr(), v.norm_sqr()


@ti.kernel
def copy_positions(px: P2, count: ti.i32):
    """px[REF] <- px[X] (at a rebuild)."""
    for i in range(count):
        px[REF, i] = px[X, i]


@ti.kernel
def scale_radii_and_calm(pv: V2, ps: R2, ball_count: ti.i32, factor: float):
    """Radius expansion step: r *= factor (mass and inertia follow), velocities zeroed."""
    for i in range(ball_count):
        ps[RADIUS, i] *= factor
        ps[MASS, i] *= factor * factor * factor
        ps[INERTIA, i] *= factor * factor * factor * factor * factor
        pv[VEL, i] = vec3(0.0)
        pv[W, i] = vec3(0.0)
