"""A ball on a floor: sliding to rolling, rolling resistance, slopes; free flight and local damping.

Ball R = 10 mm, m = 11.1 g, on the facet z = 0 (kn = pi E R = 1.57e6 N/m,
omega = sqrt(kn/m) = 1.19e4 rad/s) with dt = 4e-6 s, i.e. omega dt = 0.048
(66 steps per half period of the normal spring). The ball starts at its
static overlap m g_n / kn (~7e-8 m = 7e-6 R) with no normal velocity, so the
normal force is m g_n from the first step; dp_nratio = 0.5 damps what
remains. Local damping is 0 unless stated.
"""

import math

import numpy as np
import pytest

import scenes
from conftest import REAL, round_off

R = 0.01
EMOD = 5.0e7
DT = 4.0e-6
G = 9.81
M = float(scenes.sphere_mass(R))
KN = scenes.kn_ball_facet(EMOD, R)


def floor_ball(velocity=(0, 0, 0), spin=(0, 0, 0), *, gravity=(0.0, 0.0, -G), **family):
    g_normal = -gravity[2]
    height = R - M * g_normal / KN  # static overlap
    fam = scenes.family(emod=EMOD, dp_nratio=0.5, **family)
    _, sim = scenes.build(scenes.ball_floor_toml(R, height, velocity, spin, ball_facet=fam,
                                                 gravity=gravity, dt=DT))
    return sim


def ball_state(sim):
    s = sim.state
    return s.position.to_numpy()[0], s.velocity.to_numpy()[0], s.spin.to_numpy()[0]


def test_sliding_ball_ends_rolling_at_five_sevenths():
    """Slides with v0, no spin; Coulomb friction mu m g decelerates it (v = v0 - mu g t) and spins it up
    (w = 5 mu g t / (2R)) until v = w R at t* = 2 v0 / (7 mu g); then it rolls at 5/7 v0 (angular
    momentum about the contact point, m v R + I w, is conserved by any force at that point).
    dp_mode 2: the shear dashpot is off while sliding (pure Coulomb) and damps the stick oscillation
    of the shear spring afterwards."""
    v0, mu = 0.1, 0.5
    sim = floor_ball((v0, 0, 0), fric=mu, dp_sratio=0.5, dp_mode=2)
    t_star = 2.0 * v0 / (7.0 * mu * G)  # 5.8 ms = 1456 steps
    half = int(0.5 * t_star / DT)
    sim.step(half)
    _, v, w = ball_state(sim)
    t = half * DT
    # Sliding phase: exact Coulomb deceleration; error ~ one step of mu g dt (relative 3e-4).
    assert v[0] == pytest.approx(v0 - mu * G * t, abs=2 * mu * G * DT)
    assert w[1] == pytest.approx(2.5 * mu * G * t / R, abs=2 * 2.5 * mu * G * DT / R)
    sim.step(int(1.5 * t_star / DT) - half + 500)
    _, v, w = ball_state(sim)
    # Lever arm R - overlap/2 instead of R: relative 4e-6; the stick oscillation of the shear spring
    # (velocity amplitude ~ mu g / omega_t ~ 2e-4 m/s) is damped by dp_sratio 0.5 within ~100 steps.
    assert v[0] == pytest.approx(5.0 / 7.0 * v0, rel=1e-4)
    assert w[1] == pytest.approx(v[0] / R, rel=1e-4)
    assert abs(v[1]) < 1e-12 and abs(w[0]) < 1e-9 and abs(w[2]) < 1e-9
    assert abs(v[2]) < 1e-6 * v0  # still sitting on the floor


def test_rolling_resistance_stopping_distance():
    """A ball rolling at v0 (w = v0/R) with rolling resistance mu_r: the moment mu_r R m g about the
    centre gives, with the rolling constraint and I = 2/5 m R^2,
        m a = f,  I a/R = -f R - mu_r R m g  =>  a = -mu_r g / (1 + 2/5) = -(5/7) mu_r g,
    so it stops after t = 7 v0 / (5 mu_r g) over d = v0^2 / (2|a|) = 7 v0^2 / (10 mu_r g).
    Errors: one step of travel (v0 dt / d ~ 1e-3) and the elastic rock of the rolling spring at the end
    (mu_r g / (omega^2 R) ~ 2e-6 rad, i.e. 2e-8 m = 2e-4 d); tolerance 0.5 %."""
    v0, mu_r = 0.02, 0.3
    sim = floor_ball((v0, 0, 0), (0, v0 / R, 0), fric=0.5, rr_fric=mu_r, dp_sratio=0.5)
    x0 = ball_state(sim)[0][0]
    decel = 5.0 / 7.0 * mu_r * G
    t_stop = v0 / decel  # 9.5 ms = 2378 steps
    distance = 7.0 * v0 ** 2 / (10.0 * mu_r * G)  # 95 um
    half = int(0.5 * t_stop / DT)
    sim.step(half)
    _, v, w = ball_state(sim)
    assert v[0] == pytest.approx(v0 - decel * half * DT, abs=0.005 * v0)
    assert w[1] * R == pytest.approx(v[0], abs=1e-3 * v0)  # rolls without slip
    sim.step(int(1.3 * t_stop / DT) - half)
    x, v, w = ball_state(sim)
    assert x[0] - x0 == pytest.approx(distance, rel=5e-3)
    assert abs(v[0]) < 1e-3 * v0 and abs(w[1]) * R < 1e-3 * v0  # at rest (up to the rock)


def slope_gravity(tan_theta):
    theta = math.atan(tan_theta)
    return (G * math.sin(theta), 0.0, -G * math.cos(theta))


def test_ball_on_slope_steeper_than_rolling_resistance_rolls():
    """tan(theta) = 0.45 > mu_r = 0.3 (and friction 0.9 above the 0.34 needed to roll without slip):
    a = (5/7) g (sin - mu_r cos) = 0.958 m/s^2. The rolling moment starts at 0 and its spring
    (kr = ks R^2) needs ~1/4 period of the rocking mode, ~40 steps, to reach the cap, during which the
    ball gains extra speed; so the acceleration is measured between 2 ms (500 steps) and 6 ms.
    Remaining error: the damped shear-spring transient and one step (dt/T = 1e-3): 1 %."""
    mu_r = 0.3
    theta = math.atan(0.45)
    sim = floor_ball(gravity=slope_gravity(0.45), fric=0.9, rr_fric=mu_r, dp_sratio=0.5)
    x0 = ball_state(sim)[0][0]
    sim.step(500)
    x1, v1, _ = ball_state(sim)
    sim.step(1000)
    x2, v2, w2 = ball_state(sim)
    a = 5.0 / 7.0 * G * (math.sin(theta) - mu_r * math.cos(theta))
    t = 1000 * DT
    assert v2[0] - v1[0] == pytest.approx(a * t, rel=0.01)
    assert x2[0] - x1[0] == pytest.approx(v1[0] * t + 0.5 * a * t * t, rel=0.01)
    assert w2[1] * R == pytest.approx(v2[0], rel=1e-3)  # rolling, not sliding
    assert x2[0] - x0 > 10.0e-6  # vs < 1e-6 m when gentler than mu_r (next test)


def test_ball_on_slope_gentler_than_rolling_resistance_stays():
    """tan(theta) = 0.15 < mu_r = 0.3: the rolling moment holds it. It only leans on its springs:
    shear f/ks ~ g sin / omega^2 ~ 1e-8 m and rolling R M/kr ~ g sin / (omega^2) ~ 1e-8 m (twice that
    with the dynamic overshoot, no rolling dashpot). Bound: 1e-6 m, 100 x that and 17 x less than the
    rolling case travels in the same time."""
    sim = floor_ball(gravity=slope_gravity(0.15), fric=0.9, rr_fric=0.3, dp_sratio=0.5)
    x0 = ball_state(sim)[0][0]
    sim.step(1500)
    x, v, _ = ball_state(sim)
    assert abs(x[0] - x0) < 1.0e-6
    assert abs(v[0]) < 1.0e-3 * 0.958 * 1500 * DT  # << the rolling case's a t


def test_ball_dropped_on_a_conveyor_ends_rolling_at_two_sevenths():
    """A ball at rest on a floor moving at u along x (facet velocity): in the floor's frame it slides
    at -u and ends rolling at -5/7 u, so in the lab it moves at 2/7 u with w R = -5/7 u (contact point
    moving with the floor). Same physics and tolerance as the sliding test; t* = 2 u / (7 mu g)."""
    u, mu = 0.05, 0.5
    fam = scenes.family(emod=EMOD, dp_nratio=0.5, fric=mu, dp_sratio=0.5, dp_mode=2)
    text = scenes.scene_toml([scenes.ball((0, 0, R - M * G / KN), R)],
                             [scenes.facet("belt", (0, 0, 0), (0, 0, 1), velocity=(u, 0, 0))],
                             ball_facet=fam, gravity=(0, 0, -G), dt=DT)
    _, sim = scenes.build(text)
    t_star = 2.0 * u / (7.0 * mu * G)  # 2.9 ms = 728 steps
    sim.step(int(t_star / DT) + 700)
    _, v, w = ball_state(sim)
    assert v[0] == pytest.approx(2.0 / 7.0 * u, rel=1e-4)
    assert w[1] * R == pytest.approx(-5.0 / 7.0 * u, rel=1e-4)
    assert abs(v[2]) < 1e-6 * u


# --- free flight: integration and local damping ------------------------------------------

def free_ball(velocity, damping, dt=1.0e-4):
    text = scenes.scene_toml([scenes.ball((0, 0, 1.0), 1.0e-3, velocity)], gravity=(0.0, 0.0, -G),
                             damping=damping, dt=dt)
    return scenes.build(text)[1]


@pytest.mark.parametrize("alpha", [0.0, 0.7])
def test_free_fall_with_local_damping(alpha):
    """Falling (v0 < 0, so sign(v) is defined from the first step): gravity is the whole unbalanced
    force and local damping removes alpha of it, v_n = v0 - (1 - alpha) g n dt, x_n = x0 + dt sum v_k
    (leapfrog). The horizontal component carries no force, so damping leaves it alone. Round-off only."""
    dt, n = 1.0e-4, 200
    v0 = np.array([0.05, 0.0, -0.01])
    sim = free_ball(v0, alpha, dt)
    sim.step(n)
    x, v, w = ball_state(sim)
    k = np.arange(1, n + 1)
    vz = v0[2] - (1.0 - alpha) * G * k * dt
    assert v[2] == pytest.approx(vz[-1], rel=round_off(1e-12))
    assert v[0] == REAL(v0[0]) and v[1] == 0.0
    assert x[2] == pytest.approx(1.0 + dt * vz.sum(), rel=round_off(1e-12))
    assert x[0] == pytest.approx(v0[0] * n * dt, rel=round_off(1e-12))
    assert np.all(w == 0.0)


def test_damped_fall_from_rest():
    """From rest, sign(v) = 0 in the first step; whichever convention is used there, every later step
    loses alpha g dt, so v_n lies within alpha g dt of -(1 - alpha) g n dt. (A sign(0) = +1 convention
    applied to a downward force would add damping to gravity, (1 + alpha) g dt, and fail.)"""
    dt, n, alpha = 1.0e-4, 100, 0.7
    sim = free_ball((0.0, 0.0, 0.0), alpha, dt)
    sim.step(n)
    v = ball_state(sim)[1]
    assert abs(v[2] + (1.0 - alpha) * G * n * dt) <= alpha * G * dt * (1 + 1e-9)
