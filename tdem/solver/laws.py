"""Contact laws as pure Taichi functions .

A law takes geometry, relative motion, per-contact constants and history and
returns force, moment and the new history. It indexes no field, so a single
contact can be checked against closed-form results (tests/test_laws.py).

Sign convention (model.md Formulas, notation): the contact normal ``n`` points
from piece 1 to piece 2; the returned force and moment act on piece 2, and
their negatives on piece 1. Relative motion is that of piece 2 with respect to
piece 1 at the contact point.

Every quantity is of the run's real type (``float``, ``vec3``: f64, or f32 in mixed precision,
tdem.solver.storage).
"""


import math
import typing

import taichi as ti

vec3 = ti.math.vec3

def define_types() -> None:
    """(Re)make ContactConstants and ContactResult in the run's real type. A struct's scalar fields
    take Taichi's default float type when the struct type is made, not when a kernel compiles, so
    tdem.solver.runtime.init calls this after ti.init; kernels look the names up when they compile.
    The functions below take and return them unannotated for the same reason."""
    global ContactConstants, ContactResult
    # Per-contact constants, computed once per pair (kn, ks, damping, limits).
    ContactConstants = ti.types.struct(
        kn=float,  # normal stiffness [N/m]
        ks=float,  # shear stiffness [N/m]
        cn=float,  # normal dashpot coefficient [N s/m]
        cs=float,  # shear dashpot coefficient [N s/m]
        fric=float,  # Coulomb friction coefficient [-]
        kr=float,  # rolling stiffness [N m/rad]
        rr_limit=float,  # rolling moment limit per unit spring normal force, mu_r * Rbar [m]
        dp_mode=ti.i32,  # PFC dp_mode 0..3
    )
    # What the law returns: load on piece 2 and the new history.
    ContactResult = ti.types.struct(
        force=vec3,  # total contact force on piece 2 [N]
        moment=vec3,  # rolling-resistance moment on piece 2 [N m]
        shear_spring=vec3,  # new linear shear force (history) [N]
        roll_moment=vec3,  # new rolling moment (history) [N m]
        normal_spring=float,  # linear normal force F_n^l >= 0 [N]
        sliding=ti.i32,  # 1 when the Coulomb limit was reached this step
    )


define_types()  # at import, before ti.init: f32 scalars, until runtime.init makes them again


# Rows of the family table: the three contact families of the paper's Table 1.
BALL_BALL, BALL_FACET, BALL_PEBBLE = 0, 1, 2
FAMILY_NAMES = ("ball_ball", "ball_facet", "ball_pebble")

# Family parameter columns of Model.family_params (one row per contact family).
EMOD, KRATIO, FRIC, RR_FRIC, DP_NRATIO, DP_SRATIO, DP_MODE = range(7)
FAMILY_PARAM_COUNT = 7
# Columns the device table adds, derived once from the above (with_derived): they
# save a root and a division per contact and step.
INV_KRATIO, SQRT_INV_KRATIO = 7, 8
DEVICE_PARAM_COUNT = 9


def with_derived(params):
    """The (families, FAMILY_PARAM_COUNT) table with the derived columns the kernels read appended."""
    import numpy as np

    params = np.asarray(params, np.float64)
    out = np.zeros((params.shape[0], DEVICE_PARAM_COUNT))
    out[:, :FAMILY_PARAM_COUNT] = params[:, :FAMILY_PARAM_COUNT]
    kratio = params[:, KRATIO]
    safe = np.where(kratio > 0.0, kratio, 1.0)
    out[:, INV_KRATIO] = np.where(kratio > 0.0, 1.0 / safe, 0.0)
    out[:, SQRT_INV_KRATIO] = np.sqrt(out[:, INV_KRATIO])
    return out


@ti.func
def rrlinear_constants(params: ti.template(), family: ti.i32, radius_1: float, radius_2: float,
                       mass_1: float, mass_2: float):
    """Deformability method and rrlinear constants for one pair.

    ``radius_1 <= 0`` marks piece 1 as a facet (zero curvature) and
    ``mass_1 <= 0`` as infinitely heavy. ``params`` is a with_derived table. model.md Formulas 2:
    kn = pi E r_min^2 / L with L the sum of the curved radii; ks = kn/kratio;
    section 1: c = 2 beta sqrt(m_c k), kr = ks Rbar^2, limit mu_r Rbar F_n.
    """
    emod = params[family, EMOD]
    r_min = radius_2
    inv_length = 1.0 / radius_2
    rbar = radius_2
    if radius_1 > 0.0:
        r_min = ti.min(radius_1, radius_2)
        inv_length = 1.0 / (radius_1 + radius_2)
        rbar = radius_1 * radius_2 * inv_length
    m_c = mass_2
    if mass_1 > 0.0:
        m_c = mass_1 * mass_2 / (mass_1 + mass_2)
    kn = math.pi * emod * r_min * r_min * inv_length
    ks = kn * params[family, INV_KRATIO]
    root_mk = ti.sqrt(m_c * kn)  # sqrt(m_c ks) = sqrt(m_c kn) sqrt(1/kratio)
    return ContactConstants(
        kn=kn,
        ks=ks,
        cn=2.0 * params[family, DP_NRATIO] * root_mk,
        cs=2.0 * params[family, DP_SRATIO] * root_mk * params[family, SQRT_INV_KRATIO],
        fric=params[family, FRIC],
        kr=ks * rbar * rbar,
        rr_limit=params[family, RR_FRIC] * rbar,
        dp_mode=ti.cast(params[family, DP_MODE], ti.i32),
    )


@ti.func
def carry_into_plane(stored: vec3, normal: vec3, twist_angle: float) -> vec3:
    """Rotate a stored tangential vector into the current contact plane.

    The contact plane turns with the normal and spins with the pair's mean
    spin about it; projecting onto the new plane and restoring the magnitude
    approximates the first, a small rotation by ``twist_angle`` about the normal
    the second (the rigid-rotation update of PFC / Yade ScGeom).
    """
    result = vec3(0.0)
    magnitude_sq = stored.norm_sqr()
    if magnitude_sq > 0.0:  # one square root and one division (a new contact has none to carry)
        carried = stored - stored.dot(normal) * normal
        carried = carried + twist_angle * normal.cross(carried)
        carried_sq = carried.norm_sqr()
        if carried_sq > 0.0:
            result = carried * ti.sqrt(magnitude_sq / carried_sq)
    return result


# Sub-models: normal x tangential x rolling (LIGGGHTS contact_models.h), each
# owning its part of the history. A law composes one of each.


@ti.func
def linear_normal(c, overlap: float, normal_speed: float):
    """Linear spring and dashpot: (spring force F_n^l >= 0, dashpot force) [N]; dp_mode 1/3 allow no tension."""
    spring = c.kn * overlap
    damping = -c.cn * normal_speed
    if (c.dp_mode == 1 or c.dp_mode == 3) and spring + damping < 0.0:
        damping = -spring  # no tension from the dashpot
    return spring, damping


@ti.func
def coulomb_tangential(c, normal: vec3, shear_velocity: vec3, normal_spring: float,
                       shear_old: vec3, twist_angle: float, active_fraction: float, dt: float):
    """Incremental linear shear spring capped at fric x F_n^l, with a shear dashpot.

    Returns (new shear spring force = history, dashpot force, 1 when sliding).
    """
    shear_spring = carry_into_plane(shear_old, normal, twist_angle)
    shear_spring -= c.ks * shear_velocity * dt * active_fraction
    sliding = 0
    shear_limit = c.fric * normal_spring
    shear_sq = shear_spring.norm_sqr()
    if shear_sq > shear_limit * shear_limit:  # squares first: the root only when sliding
        sliding = 1
        shear_spring *= shear_limit / ti.sqrt(shear_sq)
    shear_damping = -c.cs * shear_velocity
    if sliding == 1 and c.dp_mode >= 2:
        shear_damping = vec3(0.0)
    return shear_spring, shear_damping, sliding


@ti.func
def linear_rolling(c, normal: vec3, rel_spin: vec3, normal_spring: float, roll_old: vec3,
                   twist_angle: float, dt: float) -> vec3:
    """Rolling spring kr on the bend part of the relative rotation, capped at mu_r Rbar F_n^l; no twist, no dashpot."""
    rel_rotation = rel_spin * dt
    bend = rel_rotation - rel_rotation.dot(normal) * normal
    roll_moment = carry_into_plane(roll_old, normal, twist_angle)
    roll_moment -= c.kr * bend
    roll_limit = c.rr_limit * normal_spring
    roll_sq = roll_moment.norm_sqr()
    if roll_sq > roll_limit * roll_limit:
        roll_moment *= roll_limit / ti.sqrt(roll_sq)
    return roll_moment


@ti.func
def rrlinear(c, overlap: float, normal: vec3, rel_velocity: vec3, rel_spin: vec3,
             mean_spin: vec3, shear_old: vec3, roll_old: vec3, was_active: ti.i32, dt: float):
    """PFC linear rolling-resistance law (rrlinear, lin_mode 0) for one step.

    overlap [m] > 0 in contact; normal: unit, piece 1 -> piece 2; rel_velocity
    [m/s]: velocity of piece 2 relative to piece 1 at the contact point;
    rel_spin [rad/s]: spin of piece 2 minus piece 1; mean_spin [rad/s]: mean
    spin of the two pieces (turns the contact plane); shear_old, roll_old:
    history from the previous step; was_active: 1 if in contact last step.
    model.md Formulas 1.
    """
    normal_speed = rel_velocity.dot(normal)  # > 0 separating
    shear_velocity = rel_velocity - normal_speed * normal
    twist_angle = mean_spin.dot(normal) * dt

    # First step of a new contact: only the fraction of the step spent in
    # contact loads the shear spring (PFC's c_a = -delta / d_delta_n).
    active_fraction = 1.0
    approach = -normal_speed * dt
    if was_active == 0 and approach > 0.0:
        active_fraction = ti.min(1.0, overlap / approach)

    normal_spring, normal_damping = linear_normal(c, overlap, normal_speed)
    shear_spring, shear_damping, sliding = coulomb_tangential(c, normal, shear_velocity, normal_spring, shear_old,
                                                              twist_angle, active_fraction, dt)
    roll_moment = linear_rolling(c, normal, rel_spin, normal_spring, roll_old, twist_angle, dt)
    force = (normal_spring + normal_damping) * normal + shear_spring + shear_damping
    return ContactResult(force=force, moment=roll_moment, shear_spring=shear_spring,
                         roll_moment=roll_moment, normal_spring=normal_spring, sliding=sliding)


def rrlinear_normal_stiffness(row, radius_1: float, radius_2: float) -> float:
    """rrlinear_constants' kn [N/m] on the host, for one family's parameter row (Model.family_params)
    and two radii (``radius_1 <= 0``: a facet): what the critical time step uses. A test keeps it
    equal to the device's kn."""
    r_min, inv_length = radius_2, 1.0 / radius_2
    if radius_1 > 0.0:
        r_min, inv_length = min(radius_1, radius_2), 1.0 / (radius_1 + radius_2)
    return math.pi * float(row[EMOD]) * r_min * r_min * inv_length


class Law(typing.NamedTuple):
    """A registered contact law: its per-contact constants (a ti.func of the family table, the
    family and the two pieces; their ``kn`` is the normal stiffness the servo sums), its evaluation
    (a ti.func of the constants, geometry, motion and history) and its normal stiffness on the host
    (the critical time step's)."""

    constants: typing.Callable
    evaluate: typing.Callable
    normal_stiffness: typing.Callable


# One registry of contact laws, addressed by the name a family's config gives
# (contact.<family>.model; tdem.config.CONTACT_MODELS lists the same names).
# The contact kernel picks a family's law at compile time.
LAWS = {"rrlinear": Law(rrlinear_constants, rrlinear, rrlinear_normal_stiffness)}


def family_laws(key: str) -> tuple:
    """The LAWS entry of each family, from a key of comma-joined law names in family order (what a
    kernel takes as a template argument: a string is hashable, a tuple of functions is not)."""
    return tuple(LAWS[name] for name in key.split(","))


def one_listed_law(key: str) -> bool:
    """True when the families a listed contact can be (ball_ball, ball_pebble, and ball_facet for
    cap grips) use the same law (one inlined copy serves them all)."""
    names = key.split(",")
    return names[BALL_BALL] == names[BALL_PEBBLE] == names[BALL_FACET]


@ti.func
def evaluate(law: ti.template(), params: ti.template(), family: ti.i32, radius_1: float, radius_2: float,
             mass_1: float, mass_2: float, overlap: float, normal: vec3, rel_velocity: vec3, rel_spin: vec3,
             mean_spin: vec3, shear_old: vec3, roll_old: vec3, was_active: ti.i32, dt: float):
    """One contact of any piece pair for one step: the law's result in contact, zero load and
    cleared history (the contact is lost) otherwise. ``law`` is a LAWS entry."""
    result = ContactResult(force=vec3(0.0), moment=vec3(0.0), shear_spring=vec3(0.0), roll_moment=vec3(0.0),
                           normal_spring=0.0, sliding=0)
    if overlap > 0.0:
        c = ti.static(law.constants)(params, family, radius_1, radius_2, mass_1, mass_2)
        result = ti.static(law.evaluate)(c, overlap, normal, rel_velocity, rel_spin, mean_spin, shear_old, roll_old,
                                         was_active, dt)
    return result
