"""Balls moved into cell order (tdem.solver.reorder): the same physics, the balls seen by their ids.

The oracle for every test is the same simulation with the balls left where
they were given. Moving them changes the order of the gather's sums, so the
two agree to round-off, not bit for bit: a ball's position to well under a
nanometre after a few hundred steps, where a ball mixed up with another or a
history lost or carried with the wrong sign is off by micrometres to
millimetres (the tolerances below are justified where they are set).
"""

import numpy as np
import pytest

import scenes
from test_vulkan import RTOL, assert_close  # each quantity within RTOL (1e-9) of its scale
from tdem.solver import reorder
from tdem.solver.storage import X

SPACING = 1.32e-3  # [m] the lattice the bed starts on: with the jitter, no overlaps at radii up to 0.647 mm
SIDE = 12  # sites per axis
BALLS = 1400  # more than reorder.REORDER_MIN_BALLS


def bed_toml(shuffled: bool, seed: int = 5, *, steps: int = 1, record_every: int = 1) -> str:
    """BALLS balls on random sites of a jittered lattice in a box of six walls, nearly touching (the
    list holds 0.8 pairs a ball from the start), falling under strong gravity (rolling
    resistance, friction and damping on: every history the list carries), given in lattice order or
    shuffled."""
    rng = np.random.default_rng(seed)
    axis = (np.arange(SIDE) + 0.5) * SPACING
    sites = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    chosen = np.sort(rng.permutation(len(sites))[:BALLS])
    position = sites[chosen] + rng.uniform(-0.01, 0.01, (BALLS, 3)) * SPACING
    radius = rng.uniform(0.58e-3, 0.63e-3, BALLS)
    velocity = rng.normal(0.0, 0.2, (BALLS, 3))
    if shuffled:
        order = rng.permutation(BALLS)
        position, radius, velocity = position[order], radius[order], velocity[order]
    side = SIDE * SPACING
    balls = [scenes.ball(x, r, v) for x, r, v in zip(position, radius, velocity)]
    facets = [scenes.facet(f"wall{k}", point, normal) for k, (point, normal) in enumerate([
        ((0, 0, 0), (0, 0, 1)), ((0, 0, side), (0, 0, -1)), ((0, 0, 0), (1, 0, 0)),
        ((side, 0, 0), (-1, 0, 0)), ((0, 0, 0), (0, 1, 0)), ((0, side, 0), (0, -1, 0))])]
    fam = scenes.family(emod=1.0e6, fric=0.5, rr_fric=0.2, dp_nratio=0.2, dp_sratio=0.2, dp_mode=0)
    return scenes.scene_toml(balls, facets, dt=5.0e-6, gravity=(0.0, 0.0, -300.0), damping=0.3, ball_ball=fam,
                             ball_facet=scenes.family(emod=2.0e6, fric=0.3, rr_fric=0.1, dp_nratio=0.2,
                                                      dp_sratio=0.2),
                             neighbors=dict(skin=0.1e-3), steps=steps, record_every=record_every)


def left_in_place(sim):
    """``sim`` with its balls never moved (the oracle)."""
    sim.reorderer.decayed = lambda *args: False
    return sim


def jump_fraction(sim) -> float:
    """Fraction of consecutive balls on the device farther apart than reorder's jump (computed on
    the host: the oracle of reorder.count_jumps)."""
    x = sim.state.px.to_numpy()[X, : sim.model.ball_count]
    gap = np.linalg.norm(np.diff(x, axis=0), axis=1)
    return float(np.mean(gap > reorder.JUMP_CELLS * sim.search.layout(sim.state.px)[1]))


def decayed_on_device(sim) -> bool:
    """What a rebuild now would decide (a fresh Reorderer: the oracle's own is switched off)."""
    return reorder.Reorderer().decayed(sim.state.px, sim.state.slots, sim.model.ball_count,
                                       sim.search.layout(sim.state.px))


def assert_alike(oracle, moved, names, where=""):
    """Each named State view of ``moved`` equals ``oracle``'s, ball by id, within RTOL of the oracle's scale."""
    for name in names:
        assert_close(getattr(oracle.state, name).to_numpy(), getattr(moved.state, name).to_numpy(), name + where)


def contact_pairs(sim) -> dict:
    """{(lower id, higher id): contact force on the higher id} of the ball-ball contacts."""
    owner, partner, slot = sim.state.live_pairs()
    force = sim.state.slots.force.to_numpy()[slot]
    out = {}
    for i, j, f in zip(owner, partner, force):
        out[(min(i, j), max(i, j))] = f if j > i else -f
    return out


@pytest.fixture(scope="module")
def shuffled_runs():
    """The shuffled bed 800 steps with its balls moved, twice, and left in place."""
    runs = []
    for oracle in (False, False, True):
        _, sim = scenes.build(bed_toml(shuffled=True))
        if oracle:
            left_in_place(sim)
        sim.step(800)
        runs.append(sim)
    return runs


def test_a_shuffled_bed_is_moved_into_cell_order_once(shuffled_runs):
    moved, _, oracle = shuffled_runs
    assert oracle.reorderer.reorders == 0 and jump_fraction(oracle) > 0.9  # a random order: nearly all jump
    assert decayed_on_device(oracle)
    assert moved.reorderer.reorders == 1  # at the second rebuild (the first has no list to judge by)
    assert moved.search.rebuild_count > 2
    assert jump_fraction(moved) < reorder.JUMP_FRACTION / 2  # far from decayed: no second move
    assert not decayed_on_device(moved)
    ids = moved.state.order.ids
    assert sorted(ids) == list(range(BALLS)) and not np.array_equal(ids, np.arange(BALLS))


def test_a_bed_in_lattice_order_is_left_in_place():
    _, sim = scenes.build(bed_toml(shuffled=False))
    sim.step(50)
    assert sim.search.rebuild_count >= 1 and sim.reorderer.reorders == 0 and sim.state.order.ids is None
    assert jump_fraction(sim) < reorder.JUMP_FRACTION / 2


def test_a_move_into_what_is_not_a_permutation_is_refused():
    _, sim = scenes.build(pair_toml())
    for bad in ([0, 0], [0], [1, 2]):
        with pytest.raises(ValueError, match="permutation"):
            sim.reorder(np.array(bad))
    assert not sim.reorder(np.array([0, 1])) and sim.state.order.ids is None  # already so: nothing moves


def test_a_sparse_cloud_is_left_in_place():
    """Balls far apart jump at every step of any order (empty cells lie between them), cell order
    included, and have too few contacts for their order to matter: a cloud that lists fewer than
    reorder.MIN_PAIRS_PER_BALL partners a ball is never moved (not at every rebuild)."""
    rng = np.random.default_rng(2)
    side = 0.2  # [m]: 1,100 balls of 0.5 mm, about 18 mm apart
    position = rng.uniform(0.01, side - 0.01, (1100, 3))
    balls = [scenes.ball(x, 0.5e-3, v) for x, v in zip(position, rng.normal(0.0, 20.0, (1100, 3)))]
    _, sim = scenes.build(scenes.scene_toml(balls, dt=1.0e-6, neighbors=dict(skin=0.1e-3)))
    sim.step(200)
    assert sim.search.rebuild_count > 10  # fast balls, a thin skin: a rebuild every few steps
    assert sim.reorderer.reorders == 0 and jump_fraction(sim) > 0.9
    assert sim.state.slots.used() < reorder.MIN_PAIRS_PER_BALL * sim.model.ball_count


def test_moved_balls_keep_their_ids_and_their_physics(shuffled_runs):
    moved, _, oracle = shuffled_runs
    # The balls fell about 0.5 mm: were an id mixed up, its ball would be off by about a spacing (1.3 mm).
    start = scenes.build(bed_toml(shuffled=True))[1].state.position.to_numpy()
    fallen = np.linalg.norm(oracle.state.position.to_numpy() - start, axis=1)
    assert np.median(fallen) > 1.0e-4
    # Round-off from sums taken in another order, grown over 800 steps of a collapsing bed: measured
    # 2e-14 (positions) to 4e-12 (net forces) of each quantity's largest value; the bound is 1e-9.
    assert_alike(oracle, moved, ("position", "velocity", "spin", "radius", "mass", "net_force", "facet_force",
                                 "facet_shear"))
    pairs_moved, pairs_oracle = contact_pairs(moved), contact_pairs(oracle)
    assert len(pairs_oracle) > 200  # the bed has begun to pile up
    assert pairs_moved.keys() == pairs_oracle.keys()
    assert_close(np.array(list(pairs_oracle.values())), np.array([pairs_moved[k] for k in pairs_oracle]), "forces")


def test_moved_balls_are_bitwise_repeatable(shuffled_runs):
    first, second, _ = shuffled_runs
    a, b = first.export_arrays(), second.export_arrays()
    assert a.keys() == b.keys() and "ball_order" in a
    for name in a:
        assert np.array_equal(a[name], b[name]), name


def test_a_restore_after_moving_continues_exactly(shuffled_runs):
    moved = shuffled_runs[0]
    arrays = moved.export_arrays()
    _, copy = scenes.build(bed_toml(shuffled=True))
    copy.import_arrays(arrays)
    assert np.array_equal(copy.state.order.ids, moved.state.order.ids)
    _, again = scenes.build(bed_toml(shuffled=True))
    again.import_arrays(arrays)
    for sim in (copy, again):
        sim.step(100)
    a, b = copy.export_arrays(), again.export_arrays()
    for name in a:
        assert np.array_equal(a[name], b[name]), name
    assert np.array_equal(copy.state.position.to_numpy()[:, 0] > 0, moved.state.position.to_numpy()[:, 0] > 0)


# Two balls between two walls along x: they meet obliquely (a shear history and a rolling moment
# build), part, bounce off the walls and meet again: in contact over steps 1409-1613 and 5849-6054.
MOVES = (1500, 3500, 5950)  # during the first contact, between the two, during the second


def pair_toml() -> str:
    balls = [scenes.ball((-1.0e-3, 0.0, 0.0), 1.0e-3, (0.4, 0.0, 0.0), (0.0, 0.0, 30.0)),
             scenes.ball((1.0e-3, 0.3e-3, 0.0), 0.8e-3, (-0.4, 0.0, 0.0), (5.0, 0.0, -20.0))]
    facets = [scenes.facet("left", (-2.05e-3, 0, 0), (1, 0, 0)), scenes.facet("right", (1.85e-3, 0, 0), (-1, 0, 0))]
    fam = scenes.family(emod=2.0e7, kratio=1.5, fric=0.4, rr_fric=0.3, dp_nratio=0.1, dp_sratio=0.1, dp_mode=0)
    return scenes.scene_toml(balls, facets, dt=2.0e-7, ball_ball=fam, ball_facet=scenes.family(emod=2.0e7),
                             neighbors=dict(skin=0.2e-3))


def test_a_contact_formed_broken_and_formed_again_across_moves_keeps_its_history():
    """The pair's roles swap at each move (device index 0 then holds ball 1), so the carried shear
    spring and rolling moment must change sign; a move falls in each contact and one between them."""
    _, oracle = scenes.build(pair_toml())
    _, moved = scenes.build(pair_toml())
    swap = np.array([1, 0])
    in_contact, shear = [], []
    for step in range(1, 7001):
        for sim in (oracle, moved):
            sim.step(1)
        if step in MOVES:
            assert moved.reorder(swap)
        in_contact.append(oracle.contact_count() == 1)
        assert moved.contact_count() == oracle.contact_count(), step
        if in_contact[-1]:
            shear.append(np.linalg.norm(oracle.state.slots.shear.to_numpy()[0]))
        if step % 50 == 0 or step - 1 in MOVES:
            # Round-off only (the pair is evaluated from the other ball's side): 1e-9 of each scale.
            assert_alike(oracle, moved, ("position", "velocity", "spin", "net_force"), f" at step {step}")
    edges = np.flatnonzero(np.diff(np.array(in_contact, int))) + 2  # the first step of each change
    assert edges.tolist() == [1409, 1613, 5849, 6054]
    assert min(shear) > 0.0  # the shear spring was loaded throughout both contacts
    assert moved.state.order.ids.tolist() == [1, 0]  # three swaps


def test_the_list_grows_after_a_move_and_keeps_its_history():
    """A list given room for one partner a ball overflows as the bed piles up, after the move at its
    second rebuild: it grows, and the history goes with it."""
    sims = []
    for oracle in (False, True):
        _, sim = scenes.build(bed_toml(shuffled=True), overrides=["neighbors.slots=1"])
        if oracle:
            left_in_place(sim)
        sim.step(1)
        first = sim.state.slots.capacity
        sim.step(799)
        assert sim.state.slots.capacity > first  # grown after the move
        sims.append(sim)
    moved, oracle = sims
    assert moved.reorderer.reorders == 1
    assert_alike(oracle, moved, ("position", "velocity", "spin", "net_force"))
    assert contact_pairs(moved).keys() == contact_pairs(oracle).keys()


@pytest.mark.parametrize("rings", ["pebble", "smooth"])
def test_a_specimen_moved_mid_shear_continues_alike(rings):
    """A tiny specimen mid-shear (rings free, caps as planes, bottom cap moving, top cap servoed)
    continued 300 steps with its balls moved into a random order and left in place: the pebbles, the
    rings, the smooth rings' and the planes' per-ball history follow the balls."""
    from test_vulkan import TINY
    from tdem import config
    from tdem.lifecycle import observe, procedure, stages
    from tdem.apparatus import specimen

    cfg = config.load_text(TINY, overrides=(f"ring.kind={rings}",))
    sim, spec = specimen.build_specimen(cfg)
    run = stages.Run(sim=sim, sinks=[], stage_names=("generate", "settle", "shear"), config=cfg, specimen=spec)
    stages.run_stages(run, procedure.build_stages(cfg))
    start = sim.export_arrays()
    results = []
    for move in (True, False):
        other, _ = specimen.build_specimen(cfg)
        other.import_arrays(start)
        if move:
            assert other.reorder(np.random.default_rng(3).permutation(other.model.ball_count))
        else:
            left_in_place(other)
        other.step(300)
        out = other.export_arrays()
        out["facet_loads"] = other.facet_loads()
        out["cap_state"] = np.array(other.cap_state(specimen.CAP_TOP, specimen.CAP_BOTTOM))
        out["pairs"] = contact_pairs(other)
        out["snapshot"] = observe.read_snapshot(other)
        results.append(out)
    moved, oracle = results
    assert not np.array_equal(oracle["ring_position"], start["ring_position"])  # the rings moved
    assert "ball_order" in moved and "ball_order" not in oracle
    smooth = ("ring_contact", "ring_shear", "ring_roll", "ring_active") if rings == "smooth" else ()
    for name in ("position", "velocity", "spin", "ring_position", "ring_velocity", "facet_point", "facet_loads",
                 "cap_state", "facet_shear", "facet_active", *smooth):
        assert_close(oracle[name], moved[name], name)
    assert moved["pairs"].keys() == oracle["pairs"].keys()
    # What a record writes (observe.read_snapshot): every contact by ball id, the ball-ball ones with
    # their force on the higher id and their point, the wall ones (pebbles, caps) with theirs.
    snaps = [result["snapshot"] for result in (moved, oracle)]
    balls, walls = [], []
    for snap in snaps:
        flip = np.where(snap.contact_j > snap.contact_i, 1.0, -1.0)[:, None]
        balls.append({(min(i, j), max(i, j)): np.concatenate([f, p]) for i, j, f, p in
                      zip(snap.contact_i, snap.contact_j, snap.contact_force * flip, snap.contact_point)})
        walls.append({(i, k, w): np.concatenate([f, p]) for i, k, w, f, p in
                      zip(snap.wall_ball, snap.wall_kind, snap.wall_index, snap.wall_force, snap.wall_point)})
    for got, want, least in ((balls[0], balls[1], 20), (walls[0], walls[1], 10)):
        assert got.keys() == want.keys() and len(want) > least
        assert_close(np.array(list(want.values())), np.array([got[k] for k in want]), "snapshot contacts")
    assert np.array_equal(snaps[0].radius, snaps[1].radius)


def two_stage_run_toml() -> str:
    """The shuffled bed as a run of two named cycle stages, recording every 100 steps."""
    text = bed_toml(shuffled=True, steps=300, record_every=100)
    return text.replace('kind = "cycle"', 'kind = "cycle"\nname = "fall"') + (
        '\n[[stages]]\nkind = "cycle"\nname = "more"\nsteps = 300\nrecord_every = 100\n')


@pytest.mark.slow
def test_a_run_of_moved_balls_writes_them_by_id_and_continues_from_its_stage_end(tmp_path):
    """tdem run on the shuffled bed, with its balls moved and with neighbors.reorder = false: the
    trajectories, by ball id, agree; a run --from the moved run's first stage end (a checkpoint
    holding the order) repeats its second stage bit for bit."""
    import subprocess
    import sys

    import h5py

    case = tmp_path / "bed.toml"
    case.write_text(two_stage_run_toml())

    def run(out, *extra):
        proc = subprocess.run([sys.executable, "-m", "tdem.cli", "run", str(case), "--out", str(out), *extra],
                              capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr[-2000:]
        return h5py.File(out / "results.h5", "r")

    moved, left = run(tmp_path / "moved"), run(tmp_path / "left", "--set", "neighbors.reorder=false")
    again = run(tmp_path / "again", "--from", str(tmp_path / "moved"), "--stage", "fall")
    with moved, left, again:
        a, b = moved["trajectory"]["position"][()], left["trajectory"]["position"][()]
        assert a.shape == (7, BALLS, 3)  # the initial state, then every 100 of 600 steps
        assert np.linalg.norm(a[-1] - a[0], axis=1).max() > 1.0e-4  # the bed fell
        assert_close(b, a, "trajectory position")  # by id: round-off only (see above)
        for name in ("position", "velocity", "angular_velocity"):
            tail = moved["trajectory"][name][()][-3:]
            assert again["trajectory"][name][()][-3:].tobytes() == tail.tobytes(), name
