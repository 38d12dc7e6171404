"""Gather contact loads per ball and advance it one step.

Centred-difference (leapfrog) integration as PFC's law of motion
(pfc_formulas.md section 4): v(t+dt/2) = v(t-dt/2) + (F(t)/m + g) dt,
x(t+dt) = x(t) + v(t+dt/2) dt, with the same update for spin using
I = 2/5 m r^2. Velocities held in the state are the mid-step ones, which is
also what the contact law uses for the displacement increment.

Local damping (section 3): F_d = -alpha |F| sign(v) per degree of freedom,
gravity included in F, v the last mid-step velocity.
"""


import taichi as ti

from .neighbors import F1, I1, I2, V1, V2

vec3 = ti.math.vec3
BLOCK = 64  # balls per block of a deterministic partial sum


@ti.func
def damped(load: vec3, velocity: vec3, alpha: ti.f64) -> vec3:
    """Cundall local damping applied component-wise."""
    out = load
    for c in ti.static(range(3)):
        out[c] = load[c] - alpha * ti.abs(load[c]) * ti.math.sign(velocity[c])
    return out


@ti.kernel
def gather_and_integrate(position: V1, velocity: V1, spin: V1, mass: F1, inertia: F1, ball_count: ti.i32,
                         ball_force: V1, ball_torque: V1, partner_force: V2, partner_torque: V2,
                         reverse_count: I1, reverse_slot: I2, gravity: vec3, alpha: ti.f64, dt: ti.f64,
                         net_force: V1, reference_position: V1, motion: F1,
                         facet_count: ti.i32, facet_point: V1, facet_velocity: V1):
    """Sum each ball's loads in a fixed order, then integrate it.

    net_force[j] <- undamped resultant incl. gravity [N] (unbalanced-force measures).
    motion[0] <- max displacement since the last rebuild [m] (rebuild trigger),
    motion[1] <- max speed [m/s] seen since it was last reset.
    Facets translate with their control velocity in the same launch.
    """
    slots = partner_force.shape[1]
    # Kernel-scope maxima: Taichi keeps a thread-local copy per worker (no
    # contended atomics), and a max does not depend on order.
    max_displacement_sq = 0.0
    max_speed_sq = 0.0
    for j in range(ball_count):
        force = ball_force[j]
        torque = ball_torque[j]
        for m in range(reverse_count[j]):
            s = reverse_slot[j, m]
            force += partner_force[s // slots, s % slots]
            torque += partner_torque[s // slots, s % slots]
        force += mass[j] * gravity
        net_force[j] = force
        v = velocity[j] + damped(force, velocity[j], alpha) / mass[j] * dt
        w = spin[j] + damped(torque, spin[j], alpha) / inertia[j] * dt
        x = position[j] + v * dt
        velocity[j] = v
        spin[j] = w
        position[j] = x
        ti.atomic_max(max_displacement_sq, (x - reference_position[j]).norm_sqr())
        ti.atomic_max(max_speed_sq, v.norm_sqr())
    motion[0] = ti.max(motion[0], ti.sqrt(max_displacement_sq))
    motion[1] = ti.max(motion[1], ti.sqrt(max_speed_sq))
    for f in range(facet_count):
        facet_point[f] += facet_velocity[f] * dt


@ti.kernel
def copy_vec3(source: V1, target: V1, count: ti.i32):
    for i in range(count):
        target[i] = source[i]


@ti.kernel
def scale_radii_and_calm(radius: F1, mass: F1, inertia: F1, ball_count: ti.i32, factor: ti.f64,
                         velocity: V1, spin: V1):
    """Radius expansion step: r *= factor (mass and inertia follow), velocities zeroed."""
    for i in range(ball_count):
        radius[i] *= factor
        mass[i] *= factor * factor * factor
        inertia[i] *= factor * factor * factor * factor * factor
        velocity[i] = vec3(0.0)
        spin[i] = vec3(0.0)
