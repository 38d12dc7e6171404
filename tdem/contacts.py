"""The contact kernel: every ball's half-list and facet contacts in one pass.

For each ball i the kernel evaluates the law for its listed partners q > i,
stores the force and moment on each partner in the slot (gathered later by
tdem.integrate), and sums the reactions on i locally. Inactive slots hold
zero load; they are written only when a contact breaks. Ball-facet contacts are
evaluated in the same pass, their force kept per (ball, facet) so that facet
loads are reduced deterministically. Per-contact constants come from
laws.rrlinear_constants (a few flops; cheaper here than storing them).
"""


import taichi as ti

from . import laws
from .model import BALL_BALL, BALL_FACET, BALL_PEBBLE
from .neighbors import F1, I1, I2, V1, V2

vec3 = ti.math.vec3
F2 = ti.types.ndarray(dtype=ti.f64, ndim=2)


@ti.kernel
def compute_contacts(position: V1, velocity: V1, spin: V1, radius: F1, mass: F1, body: I1,
                     family_params: F2, ball_count: ti.i32,
                     count: I1, partner: I2, shear: V2, roll: V2, active: I2,
                     partner_force: V2, partner_torque: V2,
                     facet_count: ti.i32, facet_point: V1, facet_normal: V1, facet_velocity: V1,
                     facet_shear: V2, facet_roll: V2, facet_active: I2, facet_force: V2,
                     ball_force: V1, ball_torque: V1, dt: ti.f64):
    """Contact loads for one step; ball_force/torque get the ball-side sums."""
    for i in range(ball_count):
        xi = position[i]
        vi = velocity[i]
        wi = spin[i]
        ri = radius[i]
        mi = mass[i]
        force_sum = vec3(0.0)
        torque_sum = vec3(0.0)
        for k in range(count[i]):
            j = partner[i, k]
            branch = position[j] - xi
            distance = branch.norm()
            overlap = ri + radius[j] - distance
            if overlap > 0.0:
                normal = vec3(0.0, 0.0, 1.0)
                if distance > 0.0:
                    normal = branch / distance
                family = BALL_BALL
                if body[j] >= 0:
                    family = BALL_PEBBLE
                c = laws.rrlinear_constants(family_params, family, ri, radius[j], mi, mass[j])
                point = xi + (ri - 0.5 * overlap) * normal  # PFC: mid-overlap
                arm_i = point - xi
                arm_j = point - position[j]
                rel_velocity = velocity[j] + spin[j].cross(arm_j) - vi - wi.cross(arm_i)
                r = laws.rrlinear(c, overlap, normal, rel_velocity, spin[j] - wi, 0.5 * (wi + spin[j]),
                                  shear[i, k], roll[i, k], active[i, k], dt)
                shear[i, k] = r.shear_spring
                roll[i, k] = r.roll_moment
                active[i, k] = 1
                partner_force[i, k] = r.force
                partner_torque[i, k] = arm_j.cross(r.force) + r.moment
                force_sum -= r.force
                torque_sum -= arm_i.cross(r.force) + r.moment
            elif active[i, k] == 1:  # contact broken: history and load go
                shear[i, k] = vec3(0.0)
                roll[i, k] = vec3(0.0)
                active[i, k] = 0
                partner_force[i, k] = vec3(0.0)
                partner_torque[i, k] = vec3(0.0)
        for f in range(facet_count):
            # Piece 1 is the facet, piece 2 the ball: the normal is the facet's.
            normal = facet_normal[f]
            overlap = ri - (xi - facet_point[f]).dot(normal)
            if overlap > 0.0:
                c = laws.rrlinear_constants(family_params, BALL_FACET, -1.0, ri, -1.0, mi)
                arm = -(ri - 0.5 * overlap) * normal
                rel_velocity = vi + wi.cross(arm) - facet_velocity[f]
                r = laws.rrlinear(c, overlap, normal, rel_velocity, wi, 0.5 * wi,
                                  facet_shear[i, f], facet_roll[i, f], facet_active[i, f], dt)
                facet_shear[i, f] = r.shear_spring
                facet_roll[i, f] = r.roll_moment
                facet_active[i, f] = 1
                facet_force[i, f] = r.force
                force_sum += r.force
                torque_sum += arm.cross(r.force) + r.moment
            elif facet_active[i, f] == 1:
                facet_shear[i, f] = vec3(0.0)
                facet_roll[i, f] = vec3(0.0)
                facet_active[i, f] = 0
                facet_force[i, f] = vec3(0.0)
        ball_force[i] = force_sum
        ball_torque[i] = torque_sum


@ti.kernel
def facet_loads(facet_force: V2, ball_count: ti.i32, facet_count: ti.i32, load: V1):
    """load[f] = force the balls exert on facet f [N], summed in ball order (deterministic)."""
    for f in range(facet_count):
        total = vec3(0.0)
        for i in range(ball_count):
            total -= facet_force[i, f]
        load[f] = total
