"""Listed contacts: ball i against its half-list partners (balls, ring pebbles and cap grips).

For each ball i the step kernel evaluates the law for its listed partners
q > i, stores the force and moment on each partner at the slot's load entry
(tdem.solver.neighbors.ContactSlots; gathered later by tdem.solver.integrate),
and sums the reactions on i locally. Inactive slots hold zero load; they are
written only when a contact breaks. Per-contact
constants come from the family's law (tdem.solver.laws.LAWS; a few flops, cheaper
here than storing them).

Positions are f64 and everything else of the real type (tdem.solver.storage): the branch, its
length and the contact point are found in f64 and what the law takes, cast to the real type.
"""


import taichi as ti

from tdem.solver import laws, periodic
from tdem.solver.storage import F1, I1, I2, MASS, P2, R2, RADIUS, V2, W, X, pos3
from tdem.solver.storage import V as VEL
from tdem.solver.laws import BALL_BALL, BALL_FACET, BALL_PEBBLE
from tdem.solver.neighbors import ACTIVE, ENTRY, FORCE, PARTNER, ROLL, SHEAR, TORQUE

vec3 = ti.math.vec3


@ti.func
def listed_contacts(law_key: ti.template(), cell_kind: ti.template(), params: R2, px: P2, pv: V2, ps: R2,
                    start: I1, count: I1, sv: V2, sl: V2, si: I2, image: I1, cell: F1, control: F1,
                    ball_count: ti.i32, grip_start: ti.i32, dt: float, i: ti.i32, xi: pos3, vi: vec3, wi: vec3,
                    ri: float, mi: float, force: ti.template(), torque: ti.template()):
    """Ball i's listed pairs for one step; ``force``/``torque`` get the reactions on i. In a periodic
    cell (``cell_kind``) the partner is its listed image, moving with the affine field relative to i."""
    for k in range(start[i], start[i] + count[i]):
        j = si[k, PARTNER]
        xj = px[X, j]
        if ti.static(cell_kind):
            xj += periodic.image_shift(image[k], cell)
        branch = xj - xi
        rj = ps[RADIUS, j]
        reach = ri + rj
        was_active = si[k, ACTIVE]
        # Most listed pairs are apart: decide that on squares, without a root.
        if branch.norm_sqr() < reach * reach or was_active == 1:
            distance = branch.norm()
            overlap = ti.cast(reach - distance, float)
            normal = vec3(0.0, 0.0, 1.0)
            if distance > 0.0:
                normal = ti.cast(branch * (1.0 / distance), float)
            point = xi + (ri - 0.5 * overlap) * normal  # PFC: mid-overlap
            arm_i = ti.cast(point - xi, float)
            arm_j = ti.cast(point - xj, float)
            wj = pv[W, j]
            rel_velocity = pv[VEL, j] + wj.cross(arm_j) - vi - wi.cross(arm_i)
            if ti.static(cell_kind):
                rel_velocity += ti.cast(periodic.affine_velocity(control, branch[2]), float)
            family = BALL_BALL
            if j >= grip_start:
                family = BALL_FACET  # glued balls and ridge pebbles are part of a cap
            elif j >= ball_count:
                family = BALL_PEBBLE
            r = laws.ContactResult(force=vec3(0.0), moment=vec3(0.0), shear_spring=vec3(0.0),
                                   roll_moment=vec3(0.0), normal_spring=0.0, sliding=0)
            if ti.static(laws.one_listed_law(law_key)):  # one inlined copy of the law serves both
                r = laws.evaluate(ti.static(laws.family_laws(law_key)[BALL_BALL]), params, family, ri, rj, mi, ps[MASS, j],
                                  overlap, normal, rel_velocity, wj - wi, 0.5 * (wi + wj), sv[k, SHEAR],
                                  sv[k, ROLL], was_active, dt)
            else:
                for f in ti.static((BALL_BALL, BALL_PEBBLE, BALL_FACET)):
                    if family == f:
                        r = laws.evaluate(ti.static(laws.family_laws(law_key)[f]), params, f, ri, rj, mi, ps[MASS, j],
                                          overlap, normal, rel_velocity, wj - wi, 0.5 * (wi + wj), sv[k, SHEAR],
                                          sv[k, ROLL], was_active, dt)
            sv[k, SHEAR] = r.shear_spring
            sv[k, ROLL] = r.roll_moment
            si[k, ACTIVE] = 1 if overlap > 0.0 else 0
            entry = si[k, ENTRY]  # the partner's loads are gathered from consecutive entries
            sl[entry, FORCE] = r.force
            sl[entry, TORQUE] = arm_j.cross(r.force) + r.moment
            force -= r.force
            torque -= arm_i.cross(r.force) + r.moment
