"""Verlet half list against a brute-force O(N^2) oracle; slot growth; history across rebuilds.

The oracle (scenes.brute_force_pairs) lists every pair i < j with
|x_i - x_j| < r_i + r_j + skin using the same squared comparison as the
engine. Pair sets are compared exactly: with random f64 positions the chance
that a pair distance falls within round-off (~1e-19 m) of its cutoff is nil.
"""

import numpy as np
import pytest

import scenes
from tdem.solver import neighbors


def cloud_toml(position, radius, velocity=None, *, neighbors=None, dt=1.0e-6, ball_ball=None):
    velocity = np.zeros_like(position) if velocity is None else velocity
    balls = [scenes.ball(x, r, v) for x, r, v in zip(position, radius, velocity)]
    return scenes.scene_toml(balls, dt=dt, ball_ball=ball_ball or scenes.family(emod=1.0e7),
                             neighbors=neighbors)


def polydisperse(n=400, seed=1):
    """n balls, radii 0.5-1 mm (ratio 1:2), in a 14 mm box, some of them overlapping by up to 0.2 r_min."""
    rng = np.random.default_rng(seed)
    return scenes.random_cloud(n, 0.5e-3, 1.0e-3, 14.0e-3, rng, max_overlap=0.2)


def check_half_list(sim, position, radius):
    """The list equals the oracle at ``position``, has no duplicates and only partners q > i."""
    pairs = scenes.listed_pairs(sim)
    assert all(q > i for i, q in pairs), "a row lists a partner q <= i"
    assert len(pairs) == len(set(pairs)), "a pair is listed twice"
    oracle = scenes.brute_force_pairs(position, radius, sim.model.skin)
    missing, extra = oracle - set(pairs), set(pairs) - oracle
    assert not missing and not extra, f"missing {sorted(missing)[:5]}, extra {sorted(extra)[:5]}"
    return oracle


def test_half_list_matches_brute_force_and_after_moves():
    position, radius = polydisperse()
    _, sim = scenes.build(cloud_toml(position, radius))
    skin = sim.model.skin
    assert skin == pytest.approx(0.2 * radius.min())  # the documented default
    sim.rebuild()
    oracle = check_half_list(sim, position, radius)
    overlapping = scenes.brute_force_pairs(position, radius, 0.0)
    assert len(overlapping) > 20 and len(oracle) > len(overlapping)  # the case exercises both

    # Random displacements larger than half the skin, then a rebuild.
    rng = np.random.default_rng(2)
    moved = position + rng.uniform(-1.0, 1.0, position.shape) * 3.0 * skin
    assert np.abs(moved - position).max() > 0.5 * skin
    sim.state.position.from_numpy(moved)
    sim.rebuild()
    check_half_list(sim, moved, radius)


def test_load_entries_number_each_partners_slots_consecutively():
    """The gather reads each particle's loads from consecutive entries: the listed slots ordered by
    partner, then by slot (the oracle: a lexsort of the listed slots). ENTRY and SOURCE are inverse
    maps over them, the reverse list holds each particle's entries, the host's entries() agrees
    with the device, and loads written by slot read back by slot."""
    position, radius = polydisperse()
    _, sim = scenes.build(cloud_toml(position, radius))
    sim.step(5)
    slots, reverse = sim.state.slots, sim.state.reverse
    si, rev = slots.si.to_numpy(), reverse.rev.to_numpy()
    start, count = slots.start.to_numpy(), slots.rows()
    listed = np.concatenate([np.arange(start[i], start[i] + count[i]) for i in range(len(count))])
    partner = si[listed, neighbors.PARTNER]
    by_entry = listed[np.lexsort((listed, partner))]  # entry e holds the loads of slot by_entry[e]
    assert len(listed) > 150 and np.bincount(partner).max() >= 3  # particles with several slots each
    entries = np.arange(len(listed))
    assert np.array_equal(si[entries, neighbors.SOURCE], by_entry)
    assert np.array_equal(si[by_entry, neighbors.ENTRY], entries)
    first = 0
    for q in range(sim.model.particle_count):
        n = rev[q, 0]
        assert np.array_equal(rev[q, 1:1 + n], np.arange(first, first + n))
        assert np.all(si[si[rev[q, 1:1 + n], neighbors.SOURCE], neighbors.PARTNER] == q)
        first += n
    host_slot, host_entry = slots.entries()
    assert np.array_equal(host_slot, listed) and np.array_equal(host_entry, si[listed, neighbors.ENTRY])

    loads = np.random.default_rng(4).normal(size=(slots.capacity, 3))
    loads[np.setdiff1d(np.arange(slots.capacity), listed)] = 0.0  # unlisted slots carry no load
    slots.force.from_numpy(loads)
    assert np.array_equal(slots.force.to_numpy(), loads)
    stored = slots.sl.to_numpy()[:, neighbors.FORCE]
    assert np.array_equal(stored[si[listed, neighbors.ENTRY]], loads[listed])


def test_list_stays_valid_while_stepping():
    """Stepping rebuilds on its own: after every step the list is the oracle at the positions of the
    last rebuild (reference_position), every touching pair is listed, and no particle has moved more
    than half the skin (+ one step) since that rebuild (the Verlet guarantee).

    Initial speeds are kept below skin / (2 * 20 dt) so that the first check interval (20 steps, see
    test_first_check_interval_accounts_for_initial_velocities) is not what is tested here."""
    rng = np.random.default_rng(3)
    position, radius = scenes.random_cloud(300, 0.5e-3, 1.0e-3, 14.0e-3, rng)
    dt = 1.0e-6
    velocity = rng.normal(0.0, 0.5, position.shape)  # [m/s]
    speed = np.linalg.norm(velocity, axis=1)
    velocity *= np.minimum(1.0, 2.0 / speed)[:, None]  # <= 2 m/s: 20 steps move <= 0.4 skin
    _, sim = scenes.build(cloud_toml(position, radius, velocity, dt=dt))
    skin = sim.model.skin
    sim.step(1)
    rebuilds_before = sim.search.rebuild_count
    for step in range(300):
        sim.step(1)
        x = sim.state.position.to_numpy()
        ref = sim.state.reference_position.to_numpy()
        pairs = set(check_half_list(sim, ref, radius))
        touching = scenes.brute_force_pairs(x, radius, 0.0)
        assert touching <= pairs, f"step {step}: contacts not listed: {sorted(touching - pairs)[:5]}"
        vmax = np.linalg.norm(sim.state.velocity.to_numpy(), axis=1).max()
        assert np.linalg.norm(x - ref, axis=1).max() <= 0.5 * skin + vmax * dt
    # 300 steps at up to 2 m/s move the fastest balls 0.6 mm, 6 skins (0.1 mm): several rebuilds.
    assert sim.search.rebuild_count - rebuilds_before >= 3


def _approach_toml(skin):
    r = 1.0e-3
    gap = 2.2e-5  # just over the small skin: not listed at the first rebuild
    speed = 1.5  # [m/s]; with dt 1e-6 the gap closes in ~15 steps
    balls = [scenes.ball((0, 0, 0), r), scenes.ball((2 * r + gap, 0, 0), r, velocity=(-speed, 0, 0))]
    return scenes.scene_toml(balls, dt=1.0e-6, ball_ball=scenes.family(emod=1.0e8),
                             neighbors=dict(skin=skin))


def test_first_check_interval_accounts_for_initial_velocities():
    """A valid Verlet list makes the trajectory independent of the skin, here bit for bit (two balls,
    same arithmetic once the pair is listed). Skin 0.02 r: the pair is outside it at the first rebuild
    and closes the 0.022 r gap at 1.5 m/s (1.5e-3 r per step) in ~15 steps; skin 0.5 r: listed from the
    start. Peak overlap v/omega ~ 1% r: an ordinary impact."""
    _, small = scenes.build(_approach_toml(0.02e-3))
    _, large = scenes.build(_approach_toml(0.5e-3))
    small.step(60)
    large.step(60)
    np.testing.assert_array_equal(small.state.position.to_numpy(), large.state.position.to_numpy())
    np.testing.assert_array_equal(small.state.velocity.to_numpy(), large.state.velocity.to_numpy())


def test_slot_overflow_grows_capacity():
    position, radius = polydisperse()
    # A skin of one largest radius lists well over one partner per ball: the list of one slot
    # per ball overflows.
    _, sim = scenes.build(cloud_toml(position, radius, neighbors=dict(slots=1, skin=1.0e-3)))
    balls = sim.model.ball_count
    assert sim.state.slots.capacity == balls
    sim.rebuild()
    check_half_list(sim, position, radius)
    counts = sim.state.slots.rows()
    assert counts.sum() > balls and sim.state.slots.capacity >= counts.sum()


@pytest.mark.parametrize("big_first", [True, False])
def test_crowded_big_ball_loses_no_contact(big_first):
    """60 small balls pressed into one big ball on one side (big ball first: its row overflows, and
    holds more partners than the counting pass keeps as candidates; big ball last: its reverse list
    overflows). After one step from rest the big ball's velocity
    must equal dt/M times the sum of all 60 spring forces (kn delta n), each computed by hand."""
    rng = np.random.default_rng(5)
    R, r = 5.0e-3, 0.5e-3
    directions = []
    while len(directions) < 60:  # upper hemisphere, small balls apart from each other
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        d[2] = abs(d[2])
        if all(np.linalg.norm((R + r) * (d - e)) > 2.2 * r for e in directions):
            directions.append(d)
    directions = np.array(directions)
    overlap = rng.uniform(0.01, 0.05, 60) * r
    small = directions * (R + r - overlap)[:, None]
    if big_first:
        position, radius = np.vstack([[0, 0, 0], small]), np.r_[R, np.full(60, r)]
    else:
        position, radius = np.vstack([small, [0, 0, 0]]), np.r_[np.full(60, r), R]
    big = 0 if big_first else 60
    emod = 1.0e7
    dt = 1.0e-7
    _, sim = scenes.build(cloud_toml(position, radius, dt=dt, ball_ball=scenes.family(emod=emod)))
    assert sim.model.initial_slots < 60
    sim.step(1)
    check_half_list(sim, position, radius)
    if big_first:  # its row is written from a search of the cells, not from the counting pass's candidates
        assert sim.state.slots.rows()[big] > neighbors.FOUND_PER_BALL
    else:
        assert sim.state.reverse.capacity >= 60
    kn = scenes.kn_ball_ball(emod, R, r)
    force_on_big = -(kn * overlap[:, None] * directions).sum(0)  # springs only: at rest, no dashpot
    mass = scenes.sphere_mass(R)
    # Round-off only: ~60 terms of ~1e-3 N each summed in f64.
    np.testing.assert_allclose(sim.state.velocity.to_numpy()[big], force_on_big / mass * dt,
                               rtol=1e-9, atol=1e-12 * np.abs(force_on_big).max() / mass * dt)
    assert np.abs(force_on_big).max() > 0.1 * np.abs(kn * overlap).sum()  # one-sided: a net force


def sheared_pair_toml(bystander_near: bool):
    """Balls 0 and 2 in contact, 2 sliding past 0 along y (sticking: fric 10); ball 1 is a bystander,
    within the skin of ball 0 but not touching it, or far away."""
    r = 1.0e-3
    overlap = 2.0e-6
    skin = 0.2 * r
    by = (0.0, 0.0, 2 * r + 0.5 * skin) if bystander_near else (0.0, 0.0, 60 * r)
    balls = [scenes.ball((0, 0, 0), r), scenes.ball(by, r),
             scenes.ball((2 * r - overlap, 0, 0), r, velocity=(0.0, 1.0e-3, 0.0))]
    return scenes.scene_toml(balls, dt=5.0e-8, ball_ball=scenes.family(emod=1.0e8, fric=10.0),
                             neighbors=dict(skin=skin))


def test_shear_history_survives_rebuild_in_a_new_slot():
    _, sim = scenes.build(sheared_pair_toml(bystander_near=True))
    sim.step(40)
    slot_before = scenes.slot_of(sim, 0, 2)
    assert slot_before == 1 and scenes.slot_of(sim, 0, 1) == 0  # the bystander comes first
    shear_before = sim.state.slots.shear.to_numpy()[slot_before].copy()
    ks = scenes.kn_ball_ball(1.0e8, 1.0e-3, 1.0e-3)
    # 40 steps of v_t dt loading: ~ks v_t t along -y, less the slowdown of the slip by that same force
    # (sqrt(ks / m_eff) t ~ 0.3 rad of the tangential oscillation): between 1/2 and 1 times ks v_t t.
    assert -ks * 1.0e-3 * 40 * 5.0e-8 < shear_before[1] < -0.5 * ks * 1.0e-3 * 40 * 5.0e-8

    # Take the bystander away and rebuild: the pair moves to slot 0 with its history.
    x = sim.state.position.to_numpy()
    x[1] = (0.0, 0.0, 60e-3)
    sim.state.position.from_numpy(x)
    sim.rebuild()
    slot_after = scenes.slot_of(sim, 0, 2)
    assert slot_after == 0
    np.testing.assert_array_equal(sim.state.slots.shear.to_numpy()[slot_after], shear_before)
    assert sim.state.slots.active.to_numpy()[slot_after] == 1

    # Continuing gives bit for bit the run that never had a bystander nearby.
    _, ref = scenes.build(sheared_pair_toml(bystander_near=False))
    ref.step(40)
    sim.step(40)
    ref.step(40)
    assert sim.state.slots.active.to_numpy()[scenes.slot_of(sim, 0, 2)] == 1  # still in contact
    for name in ("position", "velocity", "spin"):
        a, b = getattr(sim.state, name).to_numpy(), getattr(ref.state, name).to_numpy()
        np.testing.assert_array_equal(a[[0, 2]], b[[0, 2]])
    np.testing.assert_array_equal(sim.state.slots.shear.to_numpy()[scenes.slot_of(sim, 0, 2)],
                                  ref.state.slots.shear.to_numpy()[scenes.slot_of(ref, 0, 2)])
