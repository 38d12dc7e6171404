"""tdem.solver.laws.rrlinear / rrlinear_constants on single contacts against hand-computed values.

A small kernel evaluates the pure Taichi functions for one contact; every
expected number below is written out from model.md Formulas 1-2, not
taken from tdem. The law is a few flops in f64, so agreement is asserted to
1e-12 relative (round-off of ~10 operations is ~1e-15); in mixed precision (f32 arithmetic) to the
same count of f32 ulps, 5.4e-4 (conftest.round_off).
"""

import math

import numpy as np
import pytest
import taichi as ti

from conftest import REAL, round_off
from tdem.solver import laws

vec3 = ti.math.vec3
F1 = ti.types.ndarray(dtype=ti.f64, ndim=1)
F2 = ti.types.ndarray(dtype=ti.f64, ndim=2)

# Layout of the kernel's input vector.
IN = dict(r1=0, r2=1, m1=2, m2=3, overlap=4, normal=5, relv=8, relw=11, mean_spin=14, shear_old=17,
          roll_old=20, was_active=23, dt=24)
N_IN = 25
# Layout of the output vector.
OUT_CONST = ("kn", "ks", "cn", "cs", "fric", "kr", "rr_limit", "dp_mode")
N_OUT = 8 + 3 * 4 + 2


@ti.func
def _v(a: ti.template(), k: ti.template()) -> vec3:
    return vec3(a[k], a[k + 1], a[k + 2])


@ti.kernel
def _eval_law(params: F2, family: ti.i32, inp: F1, out: F1):
    c = laws.rrlinear_constants(params, family, inp[0], inp[1], inp[2], inp[3])
    r = laws.rrlinear(c, inp[4], _v(inp, 5), _v(inp, 8), _v(inp, 11), _v(inp, 14), _v(inp, 17),
                      _v(inp, 20), ti.cast(inp[23], ti.i32), inp[24])
    out[0] = c.kn
    out[1] = c.ks
    out[2] = c.cn
    out[3] = c.cs
    out[4] = c.fric
    out[5] = c.kr
    out[6] = c.rr_limit
    out[7] = ti.cast(c.dp_mode, ti.f64)
    for a in ti.static(range(3)):
        out[8 + a] = r.force[a]
        out[11 + a] = r.moment[a]
        out[14 + a] = r.shear_spring[a]
        out[17 + a] = r.roll_moment[a]
    out[20] = r.normal_spring
    out[21] = ti.cast(r.sliding, ti.f64)


EMOD, KRATIO, FRIC, RR_FRIC = 1.0e8, 2.5, 0.4, 0.3
R1, R2 = 1.0e-3, 1.5e-3
M1, M2 = 1.1e-5, 3.7e-5
DT = 1.0e-7
NORMAL = np.array([0.0, 0.6, 0.8])  # unit, piece 1 -> piece 2
T1 = np.array([1.0, 0.0, 0.0])  # unit, in the contact plane
T2 = np.cross(NORMAL, T1)  # unit, in the contact plane


def evaluate(*, family=0, r1=R1, r2=R2, m1=M1, m2=M2, overlap=1.0e-6, normal=NORMAL, relv=(0, 0, 0),
             relw=(0, 0, 0), mean_spin=(0, 0, 0), shear_old=(0, 0, 0), roll_old=(0, 0, 0), was_active=1,
             dt=DT, emod=EMOD, kratio=KRATIO, fric=FRIC, rr_fric=RR_FRIC, dp_nratio=0.0, dp_sratio=0.0,
             dp_mode=0):
    """Run the law once; return a dict of the constants and the result."""
    params = np.zeros((3, laws.FAMILY_PARAM_COUNT))
    params[family, [laws.EMOD, laws.KRATIO, laws.FRIC, laws.RR_FRIC, laws.DP_NRATIO, laws.DP_SRATIO,
                    laws.DP_MODE]] = [emod, kratio, fric, rr_fric, dp_nratio, dp_sratio, dp_mode]
    params = laws.with_derived(params)
    d_params = ti.ndarray(ti.f64, shape=params.shape)
    d_params.from_numpy(params)
    inp = np.zeros(N_IN)
    inp[:5] = [r1, r2, m1, m2, overlap]
    for name, value in (("normal", normal), ("relv", relv), ("relw", relw), ("mean_spin", mean_spin),
                        ("shear_old", shear_old), ("roll_old", roll_old)):
        inp[IN[name]: IN[name] + 3] = value
    inp[IN["was_active"]] = was_active
    inp[IN["dt"]] = dt
    d_in = ti.ndarray(ti.f64, shape=N_IN)
    d_in.from_numpy(inp)
    d_out = ti.ndarray(ti.f64, shape=N_OUT)
    _eval_law(d_params, family, d_in, d_out)
    out = d_out.to_numpy()
    res = dict(zip(OUT_CONST, out[:8]))
    res.update(force=out[8:11], moment=out[11:14], shear_spring=out[14:17], roll_moment=out[17:20],
               normal_spring=out[20], sliding=int(out[21]))
    return res


def close(a, b, rel=round_off(1e-12), abs_=0.0):
    """a == b within ``rel``; a vector's components within ``rel`` of its magnitude (its zero components
    hold the round-off of the others)."""
    scale = float(np.abs(np.asarray(b, np.float64)).max(initial=0.0))
    np.testing.assert_allclose(a, b, rtol=rel, atol=max(abs_, rel * scale if np.ndim(b) else 0.0))


# --- constants: deformability method -----------------------------------------

def test_constants_ball_ball():
    r = evaluate(dp_nratio=0.3, dp_sratio=0.1)
    kn = math.pi * EMOD * min(R1, R2) ** 2 / (R1 + R2)
    ks = kn / KRATIO
    m_c = M1 * M2 / (M1 + M2)
    rbar = R1 * R2 / (R1 + R2)
    close(r["kn"], kn)
    close(r["ks"], ks)
    close(r["cn"], 2 * 0.3 * math.sqrt(m_c * kn))
    close(r["cs"], 2 * 0.1 * math.sqrt(m_c * ks))
    close(r["kr"], ks * rbar ** 2)
    close(r["rr_limit"], RR_FRIC * rbar)
    assert r["fric"] == REAL(FRIC) and r["dp_mode"] == 0
    # Symmetric in the two pieces (min radius, series radius, reduced mass).
    s = evaluate(r1=R2, r2=R1, m1=M2, m2=M1, dp_nratio=0.3, dp_sratio=0.1)
    for key in ("kn", "ks", "cn", "cs", "kr", "rr_limit"):
        close(s[key], r[key])


def test_constants_ball_facet():
    # Piece 1 is a facet: radius and mass <= 0 mark a flat, infinitely heavy end.
    r = evaluate(family=1, r1=-1.0, m1=-1.0, dp_nratio=0.3, dp_sratio=0.1)
    kn = math.pi * EMOD * R2  # pi E R^2 / R
    ks = kn / KRATIO
    close(r["kn"], kn)
    close(r["ks"], ks)
    close(r["cn"], 2 * 0.3 * math.sqrt(M2 * kn))  # m_c = m_ball
    close(r["cs"], 2 * 0.1 * math.sqrt(M2 * ks))
    close(r["kr"], ks * R2 ** 2)  # Rbar = R_ball
    close(r["rr_limit"], RR_FRIC * R2)


@pytest.mark.parametrize("r1, r2", [(R1, R2), (R2, R1), (-1.0, R2), (R1, R1)])
def test_every_law_gives_the_host_the_normal_stiffness_the_device_uses(r1, r2):
    # The critical time step (host) and the servo (device) take a law's normal stiffness from it.
    for name, law in laws.LAWS.items():
        assert isinstance(law, laws.Law) and name == "rrlinear"
        row = np.zeros(laws.FAMILY_PARAM_COUNT)
        row[laws.EMOD] = EMOD
        close(law.normal_stiffness(row, r1, r2), evaluate(r1=r1, r2=r2)["kn"], rel=round_off(1e-15))
        close(law.normal_stiffness(row, r1, r2), math.pi * EMOD * (min(r1, r2) if r1 > 0 else r2) ** 2
              / ((r1 if r1 > 0 else 0.0) + r2))


def test_family_row_selects_parameters():
    # The family index picks the row; the other rows are zero (an emod of 0 would give kn = 0).
    r = evaluate(family=2)
    close(r["kn"], math.pi * EMOD * R1 ** 2 / (R1 + R2))


# --- normal force --------------------------------------------------------------

def test_normal_spring_and_dashpot_sign():
    overlap = 2.0e-6
    approach = 0.05  # [m/s] piece 2 moving towards piece 1
    r = evaluate(overlap=overlap, relv=-approach * NORMAL, dp_nratio=0.4)
    kn = math.pi * EMOD * R1 ** 2 / (R1 + R2)
    cn = 2 * 0.4 * math.sqrt(M1 * M2 / (M1 + M2) * kn)
    close(r["normal_spring"], kn * overlap)
    # Approaching: the dashpot adds to the repulsion (force on piece 2 along +n).
    close(r["force"], (kn * overlap + cn * approach) * NORMAL)
    # Separating: the dashpot subtracts.
    r = evaluate(overlap=overlap, relv=+approach * NORMAL, dp_nratio=0.4)
    close(r["force"], (kn * overlap - cn * approach) * NORMAL)
    assert cn * approach < kn * overlap  # still compressive: no clamp involved in this case


@pytest.mark.parametrize("dp_mode, clamped", [(0, False), (1, True), (2, False), (3, True)])
def test_no_tension_clamp(dp_mode, clamped):
    overlap = 1.0e-7
    separating = 0.2
    r = evaluate(overlap=overlap, relv=separating * NORMAL, dp_nratio=0.5, dp_mode=dp_mode)
    kn, cn = r["kn"], r["cn"]
    assert kn * overlap - cn * separating < 0.0  # the dashpot would pull
    expected = 0.0 if clamped else kn * overlap - cn * separating
    close(r["force"], expected * NORMAL, abs_=round_off(1e-12) * kn * overlap)
    close(r["normal_spring"], kn * overlap)  # the spring part is never clamped


# --- shear force -----------------------------------------------------------------

def test_shear_spring_increment_sticking():
    overlap = 2.0e-6
    vt = 1.0e-3 * T1 + 2.0e-3 * T2
    old = 1.0e-3 * T2
    r = evaluate(overlap=overlap, relv=vt - 0.01 * NORMAL, shear_old=old)
    ks = r["ks"]
    expected = old - ks * vt * DT  # normal part of relv does not load the shear spring
    assert np.linalg.norm(expected) < FRIC * r["normal_spring"]
    close(r["shear_spring"], expected)
    assert r["sliding"] == 0
    close(r["force"], r["normal_spring"] * NORMAL + expected)  # no dashpots


@pytest.mark.parametrize("dp_mode", [0, 1, 2, 3])
def test_coulomb_cap_uses_spring_normal_force(dp_mode):
    overlap = 1.0e-6
    approach = 0.1
    vt = 0.5 * T1  # fast slip along +t1
    old = -0.1 * T1  # history of earlier slip along +t1
    r = evaluate(overlap=overlap, relv=vt - approach * NORMAL, shear_old=old, dp_nratio=0.5, dp_sratio=0.3,
                 dp_mode=dp_mode)
    kn, cn, cs = r["kn"], r["cn"], r["cs"]
    fn_spring = kn * overlap
    assert np.linalg.norm(old - r["ks"] * vt * DT) > FRIC * fn_spring  # the trial force exceeds the limit
    assert r["sliding"] == 1
    # Capped at fric * F_n^l (spring part only, not fric * (F_n^l + F_n^d)), opposing the slip.
    close(r["shear_spring"], -FRIC * fn_spring * T1)
    dashpot = np.zeros(3) if dp_mode >= 2 else -cs * vt  # modes 2, 3: no shear dashpot while sliding
    normal_total = fn_spring + cn * approach
    close(r["force"], normal_total * NORMAL - FRIC * fn_spring * T1 + dashpot)
    if dp_mode < 2:
        # Total shear exceeds fric * F_n in modes 0 and 1 (model.md Formulas 1).
        assert np.linalg.norm(r["force"] - r["force"].dot(NORMAL) * NORMAL) > FRIC * fn_spring


@pytest.mark.parametrize("dp_mode", [2, 3])
def test_shear_dashpot_on_while_sticking(dp_mode):
    vt = 1.0e-4 * T2
    r = evaluate(overlap=1.0e-6, relv=vt, dp_sratio=0.3, dp_mode=dp_mode)
    assert r["sliding"] == 0
    close(r["force"], r["normal_spring"] * NORMAL - r["ks"] * vt * DT - r["cs"] * vt)


def test_new_contact_loads_only_the_fraction_in_contact():
    # PFC c_a = -delta / d_delta_n on the first step of a new contact.
    approach = 0.02
    overlap = 0.25 * approach * DT  # in contact for a quarter of the step
    vt = 1.0e-3 * T1
    r = evaluate(overlap=overlap, relv=vt - approach * NORMAL, was_active=0, fric=10.0)
    close(r["shear_spring"], -r["ks"] * vt * DT * 0.25)
    r = evaluate(overlap=overlap, relv=vt - approach * NORMAL, was_active=1, fric=10.0)
    close(r["shear_spring"], -r["ks"] * vt * DT)


def test_stored_shear_turns_with_the_contact_plane():
    # A stored force with a component along the new normal is projected into the plane with its
    # magnitude kept; a twist of the pair by angle a turns it by atan(a) about n.
    old = 2.0e-3 * T1 + 1.0e-3 * NORMAL
    r = evaluate(overlap=1.0e-6, shear_old=old, fric=10.0)
    close(r["shear_spring"], np.linalg.norm(old) * T1)
    twist = 1.0e-2  # [rad] per step
    r = evaluate(overlap=1.0e-6, shear_old=2.0e-3 * T1, mean_spin=twist / DT * NORMAL, fric=10.0)
    a = math.atan(twist)
    close(r["shear_spring"], 2.0e-3 * (math.cos(a) * T1 + math.sin(a) * T2))


# --- rolling resistance ----------------------------------------------------------

def test_rolling_moment_spring():
    rbar = R1 * R2 / (R1 + R2)
    rel_spin = 3.0 * T1 - 2.0 * T2  # [rad/s], bend only
    old = 1.0e-9 * T2
    r = evaluate(overlap=2.0e-6, relw=rel_spin, roll_old=old)
    kr = r["ks"] * rbar ** 2
    expected = old - kr * rel_spin * DT
    assert np.linalg.norm(expected) < RR_FRIC * rbar * r["normal_spring"]
    close(r["roll_moment"], expected)
    close(r["moment"], expected)


def test_rolling_moment_ignores_twist():
    rbar = R1 * R2 / (R1 + R2)
    bend = 3.0 * T1
    r = evaluate(overlap=2.0e-6, relw=bend + 50.0 * NORMAL)
    kr = r["ks"] * rbar ** 2
    # The twist part of the relative rotation carries no stiffness. The absolute tolerance covers
    # round-off of removing the 50 rad/s twist (~1e-16 * 50 * dt * kr).
    close(r["roll_moment"], -kr * bend * DT, abs_=round_off(1e-14) * kr * 50 * DT)
    r = evaluate(overlap=2.0e-6, relw=50.0 * NORMAL)
    close(r["roll_moment"], np.zeros(3), abs_=round_off(1e-14) * kr * 50 * DT)


def test_rolling_moment_cap():
    rbar = R1 * R2 / (R1 + R2)
    overlap = 1.0e-6
    rel_spin = 1.0e3 * T2
    old = -1.0e-4 * T2
    r = evaluate(overlap=overlap, relw=rel_spin, roll_old=old)
    limit = RR_FRIC * rbar * r["kn"] * overlap  # mu_r Rbar F_n^l
    assert np.linalg.norm(old - r["ks"] * rbar ** 2 * rel_spin * DT) > limit  # trial moment above the cap
    close(r["roll_moment"], -limit * T2)


def test_rolling_cap_uses_spring_normal_force_only():
    rbar = R1 * R2 / (R1 + R2)
    overlap = 1.0e-6
    r = evaluate(overlap=overlap, relw=1.0e3 * T2, roll_old=-1.0e-4 * T2, relv=-0.1 * NORMAL, dp_nratio=0.5)
    close(r["roll_moment"], -RR_FRIC * rbar * r["kn"] * overlap * T2)


def test_rolling_cap_ball_facet():
    overlap = 1.0e-6
    r = evaluate(family=1, r1=-1.0, m1=-1.0, overlap=overlap, relw=1.0e3 * T1, roll_old=-1.0e-3 * T1)
    limit = RR_FRIC * R2 * math.pi * EMOD * R2 * overlap  # Rbar = R_ball, kn = pi E R
    close(r["roll_moment"], -limit * T1)
