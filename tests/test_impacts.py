"""Normal and oblique impacts against the linear spring-dashpot closed forms.

The relative normal motion in contact is m_c x'' + 2 beta sqrt(m_c kn) x' + kn x = 0
(model.md Formulas 1: c_n = 2 beta sqrt(m_c kn)), started at x = 0 with
x' = v. Full dashpot (dp_mode 0): the contact ends at x = 0, after
t_c = pi / omega_d, with e = exp(-pi beta / sqrt(1 - beta^2)) and peak overlap
(v/omega_0) exp(-beta acos(beta) / sqrt(1 - beta^2)); no tension (dp_mode 1):
scenes.restitution_no_tension.

dt is chosen so that a contact lasts N = 500 steps. Errors, measured at
N = 100, 300, 1000 while writing these tests: first order in 1/N for the
damped cases (the dashpot sees the mid-step velocity, half a step old:
e off by ~0.6/N, peak overlap by ~0.3/N), second order when elastic (< 1e-6 at
N = 100). Tolerances: 2/N on e, 1/N on the peak overlap, and 2 steps on the
duration (counted in whole steps, so +-1 step at each end).
"""

import math

import numpy as np
import pytest

import scenes
from conftest import round_off

N = 500  # steps per contact
EMOD = 1.0e8
R = 1.0e-3
SPEED = 0.1  # [m/s] normal approach speed; peak overlap ~ 6e-4 R


def run_until_apart(sim, steps, overlap_of):
    """Step one at a time; return the overlap after each step."""
    out = np.empty(steps)
    for k in range(steps):
        sim.step(1)
        out[k] = overlap_of(sim.state.position.to_numpy())
    return out


def oscillator_ode(beta, no_tension, h=2.0e-4):
    """Independent check of the closed forms: RK4 on x'' = -(2 beta x' + x) (omega_0 = 1, v = 1),
    force clamped at 0 for no tension, until x < 0. Returns (e, peak, duration)."""
    def accel(x, v):
        f = x + 2.0 * beta * v
        return -(max(f, 0.0) if no_tension else f)
    x, v, t, peak = 0.0, 1.0, 0.0, 0.0
    while True:
        k1x, k1v = v, accel(x, v)
        k2x, k2v = v + 0.5 * h * k1v, accel(x + 0.5 * h * k1x, v + 0.5 * h * k1v)
        k3x, k3v = v + 0.5 * h * k2v, accel(x + 0.5 * h * k2x, v + 0.5 * h * k2v)
        k4x, k4v = v + h * k3v, accel(x + h * k3x, v + h * k3v)
        x_new = x + h / 6.0 * (k1x + 2 * k2x + 2 * k3x + k4x)
        v_new = v + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        if x_new < 0.0:  # interpolate to x = 0 within the step
            frac = x / (x - x_new)
            return -(v + frac * (v_new - v)), peak, t + frac * h
        x, v, t, peak = x_new, v_new, t + h, max(peak, x_new)


@pytest.mark.parametrize("beta", [0.1, 0.3, 0.6])
def test_closed_forms_against_ode(beta):
    """The oracles used below, checked against RK4 with h = 2e-4 (omega_0 = 1). The RK4 error itself is
    ~h^4; what remains is the linear interpolation to x = 0 in the last step and the sampled peak,
    both O(h^2) ~ 4e-8 (observed <= 5e-9): tolerance 1e-7."""
    e0, peak, duration = oscillator_ode(beta, no_tension=False)
    assert e0 == pytest.approx(scenes.restitution(beta), rel=1e-7)
    assert duration == pytest.approx(math.pi / math.sqrt(1.0 - beta * beta), rel=1e-7)
    assert peak == pytest.approx(scenes.peak_overlap(1.0, 1.0, beta), rel=1e-7)
    e1, _, _ = oscillator_ode(beta, no_tension=True)
    assert e1 == pytest.approx(scenes.restitution_no_tension(beta), rel=1e-7)


def two_ball_impact(r1, r2, beta, dp_mode):
    m1, m2 = float(scenes.sphere_mass(r1)), float(scenes.sphere_mass(r2))
    kn = scenes.kn_ball_ball(EMOD, r1, r2)
    omega0, omega_d = scenes.damped_oscillator(kn, m1 * m2 / (m1 + m2), beta)
    dt = math.pi / omega_d / N
    # Start 3.3 steps of travel apart: contact begins inside a step, as it generally does.
    text = scenes.two_ball_toml(r1, r2, 3.3 * SPEED * dt, SPEED, dt=dt,
                                ball_ball=scenes.family(emod=EMOD, dp_nratio=beta, dp_mode=dp_mode))
    _, sim = scenes.build(text)
    overlap = run_until_apart(sim, int(1.5 * N), lambda x: r1 + r2 - np.linalg.norm(x[1] - x[0]))
    v = sim.state.velocity.to_numpy()
    assert overlap[-1] < 0.0 and np.all(np.diff(overlap[-10:]) < 0)  # apart and separating
    e = (v[1, 0] - v[0, 0]) / SPEED
    return dict(e=e, duration=(overlap > 0).sum() * dt, t_c=math.pi / omega_d,
                peak=overlap.max(), peak_closed=scenes.peak_overlap(SPEED, omega0, beta), v=v,
                momentum=m1 * v[0] + m2 * v[1])


@pytest.mark.parametrize("r2, beta", [(R, 0.0), (R, 0.3), (1.5 * R, 0.2)])
def test_two_sphere_normal_impact(r2, beta):
    res = two_ball_impact(R, r2, beta, dp_mode=0)
    assert res["e"] == pytest.approx(scenes.restitution(beta), rel=2.0 / N)
    assert res["duration"] == pytest.approx(res["t_c"], abs=2.0 * res["t_c"] / N)
    assert res["peak"] == pytest.approx(res["peak_closed"], rel=1.0 / N)
    if beta == 0.0:  # exactly v / omega_0 and e = 1 for the undamped spring (2nd-order error)
        assert res["e"] == pytest.approx(1.0, abs=1e-5)
    # Head-on: no sideways motion; momentum stays zero to round-off.
    assert np.abs(res["v"][:, 1:]).max() == 0.0
    scale = float(scenes.sphere_mass(R)) * SPEED
    assert np.abs(res["momentum"]).max() < round_off(1e-12) * scale


def test_no_tension_dashpot_restitution():
    beta = 0.3
    full = two_ball_impact(R, R, beta, dp_mode=0)
    clamped = two_ball_impact(R, R, beta, dp_mode=1)
    e1 = scenes.restitution_no_tension(beta)
    assert e1 > scenes.restitution(beta) + 0.05  # 0.776 vs 0.672: the clamp matters at this beta
    assert clamped["e"] == pytest.approx(e1, rel=2.0 / N)
    assert clamped["e"] > full["e"] + 0.05
    # Same loading branch: the peak overlap does not depend on the clamp (force > 0 until after it).
    assert clamped["peak"] == pytest.approx(full["peak"], rel=round_off(1e-12))


def sphere_plane_impact(beta, *, tangential=0.0, fric=0.0, n=N):
    m = float(scenes.sphere_mass(R))
    kn = scenes.kn_ball_facet(EMOD, R)
    omega0, omega_d = scenes.damped_oscillator(kn, m, beta)  # m_c = m_ball for a facet
    dt = math.pi / omega_d / n
    fam = scenes.family(emod=EMOD, fric=fric, dp_nratio=beta, dp_sratio=0.0)
    text = scenes.ball_floor_toml(R, R + 3.3 * SPEED * dt, (tangential, 0.0, -SPEED), ball_facet=fam, dt=dt)
    _, sim = scenes.build(text)
    overlap = run_until_apart(sim, int(1.5 * n), lambda x: R - x[0, 2])
    assert overlap[-1] < 0.0
    return dict(v=sim.state.velocity.to_numpy()[0], w=sim.state.spin.to_numpy()[0],
                duration=(overlap > 0).sum() * dt, t_c=math.pi / omega_d, peak=overlap.max(),
                peak_closed=scenes.peak_overlap(SPEED, omega0, beta), loads=sim.facet_loads())


@pytest.mark.parametrize("beta", [0.0, 0.25])
def test_sphere_plane_normal_impact(beta):
    res = sphere_plane_impact(beta)
    e = res["v"][2] / SPEED
    assert e == pytest.approx(scenes.restitution(beta), rel=2.0 / N)
    if beta == 0.0:
        assert e == pytest.approx(1.0, abs=1e-5)
    assert res["duration"] == pytest.approx(res["t_c"], abs=2.0 * res["t_c"] / N)
    assert res["peak"] == pytest.approx(res["peak_closed"], rel=1.0 / N)
    assert np.abs(res["v"][:2]).max() == 0.0 and np.abs(res["w"]).max() == 0.0


def test_oblique_impact_gross_sliding():
    """Tangential speed 3 Vn, fric 0.1: slip never stops (needs Vt > 7/2 mu (1+e) Vn = 0.6 Vn).

    The Coulomb cap uses the spring force only, but with the full dashpot (dp_mode 0) the dashpot
    impulse integrates to c_n [x]_start^end = 0, so the friction impulse is still mu m (1+e) Vn:
    V't = Vt - mu (1+e) Vn and w' = 5 mu (1+e) Vn / (2R), with e the measured normal restitution.
    Error: first order in 1/N as for e (tolerance 2/N of the change), plus the lever arm R - x/2
    instead of R (x/R < 1e-3)."""
    mu, vt, beta = 0.1, 3.0 * SPEED, 0.2
    res = sphere_plane_impact(beta, tangential=vt, fric=mu)
    e = res["v"][2] / SPEED
    assert e == pytest.approx(scenes.restitution(beta), rel=2.0 / N)
    impulse = mu * (1.0 + e) * SPEED  # friction impulse / m
    assert res["v"][0] == pytest.approx(vt - impulse, abs=2.0 / N * impulse)
    # Friction at the contact point (-R z) along -x spins the ball about +y.
    assert res["w"][1] == pytest.approx(2.5 * impulse / R, rel=2.0 / N)
    assert abs(res["v"][1]) == 0.0 and abs(res["w"][0]) == 0.0 and abs(res["w"][2]) == 0.0
    # Still slipping at the end: contact-point speed V't - R w' > 0.
    assert res["v"][0] - R * res["w"][1] > 0.5 * vt


def test_sphere_plane_facet_load_is_the_reaction():
    """The force on the facet during contact is minus the ball's contact force: compare with the
    ball's momentum change over one step in the middle of the contact (no gravity, no damping)."""
    m = float(scenes.sphere_mass(R))
    kn = scenes.kn_ball_facet(EMOD, R)
    dt = math.pi / math.sqrt(kn / m) / 100
    _, sim = scenes.build(scenes.ball_floor_toml(R, R + 0.5 * SPEED * dt, (0.02, 0.0, -SPEED),
                                                 ball_facet=scenes.family(emod=EMOD, fric=0.5), dt=dt))
    sim.step(50)
    v0 = sim.state.velocity.to_numpy()[0].copy()
    overlap = R - sim.state.position.to_numpy()[0, 2]  # what the next step's force is computed from
    sim.step(1)
    dv = sim.state.velocity.to_numpy()[0] - v0
    load = sim.facet_loads()[0]
    np.testing.assert_allclose(load, -m * dv / dt, rtol=max(1e-9, round_off(1e-12)),
                               atol=round_off(1e-12) * np.abs(load).max())
    assert overlap > 0.0
    assert load[2] == pytest.approx(-kn * overlap, rel=round_off(1e-12))  # elastic normal spring only
    assert load[0] > 0.0  # friction on the ball opposes its +x slip; the facet is dragged along +x


@pytest.mark.parametrize("beta", [0.0, 0.25])
def test_moving_facet_bat(beta):
    """A floor moving up at w hits a ball at rest (no gravity). In the floor's frame this is the
    sphere-plane impact at speed w, so the ball leaves at (1 + e) w; the floor's point advances w dt
    a step. Same tolerances as the fixed-floor impact."""
    w = SPEED
    m = float(scenes.sphere_mass(R))
    kn = scenes.kn_ball_facet(EMOD, R)
    _, omega_d = scenes.damped_oscillator(kn, m, beta)
    dt = math.pi / omega_d / N
    text = scenes.scene_toml([scenes.ball((0, 0, R + 3.3 * w * dt), R)],
                             [scenes.facet("bat", (0, 0, 0), (0, 0, 1), velocity=(0, 0, w))],
                             ball_facet=scenes.family(emod=EMOD, dp_nratio=beta), dt=dt)
    _, sim = scenes.build(text)
    steps = int(1.5 * N)
    sim.step(steps)
    v = sim.state.velocity.to_numpy()[0]
    assert sim.state.facet_point.to_numpy()[0, 2] == pytest.approx(steps * w * dt, rel=1e-12)
    assert R - (sim.state.position.to_numpy()[0, 2] - sim.state.facet_point.to_numpy()[0, 2]) < 0.0
    assert v[2] == pytest.approx((1.0 + scenes.restitution(beta)) * w, rel=2.0 / N)
