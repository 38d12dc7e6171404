"""A cloud of colliding balls (no gravity, no facets, no local damping): momenta and energy.

200 balls, radii 0.5-1 mm, in an 11 mm box (solid fraction ~0.25), random
velocities (0.15 m/s rms) plus a converging flow, so that most balls collide
(several times) within the run. E = 1e5 Pa: a contact between two small
balls lasts pi / sqrt(kn / m_c) = 2.9e-4 s, ~290 steps of dt = 1e-6 s, and
peaks at ~4 % overlap.

Leapfrog keeps both momenta exactly in exact arithmetic: every contact force
acts with opposite signs on its two balls at one point (the mid-overlap
point), and with L = sum m x_(n+1) x v_(n+1/2) + I w_(n+1/2) (what the state
holds after a step) x_(n+1) - x_n is parallel to v_(n+1/2), so L changes by
dt * sum (x_n x F + M) = 0. Only round-off remains.
"""

import numpy as np
import pytest

import scenes
from conftest import round_off

N_BALLS = 200
EMOD = 1.0e5
DT = 1.0e-6


def cloud(ball_ball, seed=11):
    rng = np.random.default_rng(seed)
    position, radius = scenes.random_cloud(N_BALLS, 0.5e-3, 1.0e-3, 11.0e-3, rng)
    centre = position.mean(0)
    velocity = rng.normal(0.0, 0.15 / np.sqrt(3), position.shape) - 20.0 * (position - centre)
    spin = rng.normal(0.0, 50.0, position.shape)  # [rad/s]
    balls = [scenes.ball(x, r, v, w) for x, r, v, w in zip(position, radius, velocity, spin)]
    _, sim = scenes.build(scenes.scene_toml(balls, dt=DT, ball_ball=ball_ball))
    return sim, radius


def momenta(sim, radius):
    s = sim.state
    x, v, w = s.position.to_numpy(), s.velocity.to_numpy(), s.spin.to_numpy()
    m = scenes.sphere_mass(radius)
    inertia = 0.4 * m * radius ** 2
    p = (m[:, None] * v).sum(0)
    angular = (m[:, None] * np.cross(x, v)).sum(0) + (inertia[:, None] * w).sum(0)
    p_scale = (m * np.linalg.norm(v, axis=1)).sum()
    l_scale = (m * np.linalg.norm(x, axis=1) * np.linalg.norm(v, axis=1)).sum() \
        + (inertia * np.linalg.norm(w, axis=1)).sum()
    return p, angular, p_scale, l_scale


def touching_pairs(sim, radius):
    x = sim.state.position.to_numpy()
    return scenes.brute_force_pairs(x, radius, 0.0)


def test_linear_and_angular_momentum_conserved():
    fam = scenes.family(emod=EMOD, fric=0.5, rr_fric=0.2, dp_nratio=0.3, dp_sratio=0.3, dp_mode=0)
    sim, radius = cloud(fam)
    p0, l0, p_scale, l_scale = momenta(sim, radius)
    ke0 = kinetic(sim, radius)
    seen = set()
    for _ in range(8):
        sim.step(500)
        seen |= touching_pairs(sim, radius)
        p, angular, _, _ = momenta(sim, radius)
        # Round-off: each step rounds every velocity (~1e-16 relative); over 4000 steps and
        # 200 balls the sum drifts like a random walk, ~sqrt(4000 * 200) * 1e-16 ~ 1e-13 (in
        # mixed precision 6e-8 a rounding, ~5e-5, under round_off(1e-12) = 5.4e-4 as well).
        assert np.abs(p - p0).max() < round_off(1e-12) * p_scale
        assert np.abs(angular - l0).max() < round_off(1e-12) * l_scale
    assert len(seen) > 100  # many contacts (sampled every 500 steps) with friction and rolling moments
    assert kinetic(sim, radius) < 0.9 * ke0  # and they dissipate: this is not a trivial free flight


def kinetic(sim, radius, velocity=None, spin=None):
    m = scenes.sphere_mass(radius)
    v = sim.state.velocity.to_numpy() if velocity is None else velocity
    w = sim.state.spin.to_numpy() if spin is None else spin
    return 0.5 * (m * (v ** 2).sum(1)).sum() + 0.5 * (0.4 * m * radius ** 2 * (w ** 2).sum(1)).sum()


def total_energy(sim, radius):
    """Kinetic energy at the on-step velocity (mean of the two mid-step velocities around the
    current positions, so one step is taken) plus the normal springs' 1/2 kn overlap^2."""
    x = sim.state.position.to_numpy()
    v_before, w_before = sim.state.velocity.to_numpy(), sim.state.spin.to_numpy()
    sim.step(1)
    v = 0.5 * (v_before + sim.state.velocity.to_numpy())
    w = 0.5 * (w_before + sim.state.spin.to_numpy())
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    overlap = np.triu(radius[:, None] + radius[None] - d, k=1)
    i, j = np.nonzero(overlap > 0)
    r_min = np.minimum(radius[i], radius[j])
    kn = np.pi * EMOD * r_min ** 2 / (radius[i] + radius[j])
    return kinetic(sim, radius, v, w) + (0.5 * kn * overlap[i, j] ** 2).sum(), len(i)


def test_energy_conserved_without_dissipation():
    """fric 0, dashpots 0: only normal springs act, so KE + PE is conserved up to the integrator.
    For one elastic impact the rebound speed was exact to < 1e-6 at 100 steps per contact
    (test_impacts: second order); here ~290 steps per contact, hundreds of impacts, and the energy
    mid-contact carries the leapfrog's O((omega dt)^2 / 8) ~ 1.5e-5 oscillation, times the share of the
    energy held in contacts at that moment (< 10 %). Observed <= 2.1e-7; tolerance 2e-6."""
    sim, radius = cloud(scenes.family(emod=EMOD))
    e0, n0 = total_energy(sim, radius)
    assert n0 == 0
    seen = set()
    for _ in range(8):
        sim.step(500)
        seen |= touching_pairs(sim, radius)
        e, _ = total_energy(sim, radius)
        assert e == pytest.approx(e0, rel=2e-6)
    assert len(seen) > 100
