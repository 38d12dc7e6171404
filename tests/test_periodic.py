"""The periodic cell (tdem.solver.periodic, tdem.apparatus.cell): images, history across the boundaries,
momentum, the affine field, the neighbour list against a brute-force oracle, and a sheared cell end to end.

Tolerances: a pair across a boundary is the pair inside translated by a cell edge, so the two evaluate the
same law on branches that differ by the round-off of adding a 1e-2 m edge (1e-18 m on a 1e-6 m overlap,
1e-12 relative); 1e-9 of each quantity's scale sits three decades above that and six below any physical
difference (a missing image term, a lost history, a wrong affine velocity change the results by 1e-3 or
more).
"""

from pathlib import Path

import numpy as np
import pytest

import scenes
from periodic_scenes import cell_sim, family, random_cloud, set_edge
from tdem import config
from tdem.errors import ConfigError
from tdem.solver import periodic

L = 10.0e-3
QUICK_PERIODIC = Path(__file__).resolve().parent.parent / "configs" / "quick-periodic.toml"
RTOL = 1.0e-9
GRADIENT = (2.0, -1.0, -0.5)  # dvx/dz, dvy/dz, dvz/dz [1/s]: the cell shears both ways and shortens


def close(a, b, name):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    scale = max(float(np.abs(a).max()), 1e-300)
    assert float(np.abs(a - b).max()) <= RTOL * scale, f"{name}: {np.abs(a - b).max():.3e} of scale {scale:.3e}"


def pair_state(sim):
    s = sim.state
    slot = np.flatnonzero(s.slots.count.to_numpy()[:1])  # ball 0's row holds the pair when 0 < 1
    return {"velocity": s.velocity.to_numpy(), "spin": s.spin.to_numpy(),
            "shear": s.slots.shear.to_numpy()[: s.slots.used()], "roll": s.slots.roll.to_numpy()[: s.slots.used()],
            "listed": slot}


# The pair inside the cell: ball 1 at ball 0 + BRANCH, closing at 0.05 m/s with a sliding and rolling part.
BRANCH = np.array([0.35e-3, 0.2e-3, 1.96e-3])
VELOCITY = np.array([[0.01, 0.02, 0.0], [-0.01, 0.0, -0.05]])
SPIN = np.array([[0.0, 30.0, 0.0], [10.0, 0.0, -20.0]])
SOFT = family(emod=1.0e6)  # a contact of about 1,900 steps of 1e-7 s: the pair is compared mid-contact


@pytest.mark.parametrize("boundary", ["x", "y", "sheared top"])
def test_a_pair_across_each_boundary_acts_as_the_pair_inside(boundary):
    inside = cell_sim([[5e-3, 5e-3, 5e-3], [5e-3, 5e-3, 5e-3] + BRANCH], VELOCITY, (L, L, L), spin=SPIN, params=SOFT)
    first = np.array([5e-3, 5e-3, 5e-3])
    offset = np.array([3.1e-3, -1.7e-3])
    if boundary == "x":
        first[0], translation = L - 0.1e-3, np.array([L, 0.0, 0.0])
    elif boundary == "y":
        first[1], translation = L - 0.1e-3, np.array([0.0, L, 0.0])
    else:
        first[2], translation = L - 0.5e-3, np.array([*offset, L])
    second = first + BRANCH - translation
    second[:2] %= L
    across = cell_sim([first, second], VELOCITY, (L, L, L), spin=SPIN, params=SOFT)
    if boundary == "sheared top":
        set_edge(across, *offset)
        set_edge(inside, *offset)
    for sim in (inside, across):
        sim.control.gradient = GRADIENT
        sim.step(1000)
    a, b = pair_state(inside), pair_state(across)
    assert np.abs(a["shear"]).max() > 0 and np.abs(a["spin"] - SPIN).max() > 1.0  # the contact acted
    for name in ("velocity", "spin", "shear", "roll"):
        close(a[name], b[name], f"{boundary}: {name}")


def test_a_pair_crossing_the_sheared_top_keeps_its_contact_and_history():
    """Both balls rise through the top while in contact, sliding and rolling; a small skin makes the
    list rebuild many times on the way, so the pair is wrapped and changes image mid-contact."""
    velocity = VELOCITY + [0.0, 0.0, 5.0]
    offset = np.array([2.3e-3, 0.9e-3])
    low = np.array([4e-3, 6e-3, 5e-3])
    crossing_start = np.array([4e-3, 6e-3, L - BRANCH[2] - 0.2e-3])  # the upper ball crosses at step ~400
    runs = {}
    for name, start in (("inside", low), ("crossing", crossing_start)):
        sim = cell_sim([start, start + BRANCH], velocity, (L, L, L), spin=SPIN, skin=2.0e-5, params=SOFT)
        set_edge(sim, *offset)
        sim.control.gradient = GRADIENT
        codes = set()
        for _ in range(30):
            sim.step(35)
            used = sim.state.slots.used()
            codes |= set(sim.state.slots.image.to_numpy()[:used][sim.state.slots.count.to_numpy()[:1] > 0].tolist())
        runs[name] = (sim, codes)
    crossing, codes = runs["crossing"]
    assert crossing.search.rebuild_count > 10
    assert len(codes) == 2  # the pair was listed inside and across the top
    assert np.abs(crossing.state.ball_unwrap.to_numpy()[:, 2]).max() == 1.0  # a ball was wrapped
    a, b = pair_state(runs["inside"][0]), pair_state(crossing)
    assert np.abs(a["shear"]).max() > 0 and runs["inside"][0].contact_count() == 1  # still in contact
    for name in ("velocity", "spin", "shear", "roll"):
        close(a[name], b[name], f"crossing: {name}")


def test_momentum_is_kept_in_a_sheared_cell():
    """A colliding cloud with no damping: sum m v (the velocities relative to the affine field) stays put;
    the affine field itself adds none."""
    rng = np.random.default_rng(4)
    position, radius = random_cloud(120, 0.5e-3, 1.0e-3, (L, L, L), rng, gap=1.0)
    velocity = rng.normal(0.0, 0.1, position.shape)
    sim = cell_sim(position, velocity, (L, L, L), radius=radius, dt=1.0e-7, skin=1.0e-4,
                   params=scenes_family())
    sim.control.gradient = (20.0, -10.0, -2.0)
    mass = sim.state.mass.to_numpy()[:120, None]
    before = (mass * sim.state.velocity.to_numpy()).sum(0)
    scale = float((mass * np.abs(velocity)).sum())
    sim.step(4000)
    after = (mass * sim.state.velocity.to_numpy()).sum(0)
    assert sim.contact_count() > 0
    assert np.abs(after - before).max() <= 1e-12 * scale


def scenes_family():
    return family(emod=1.0e6, fric=0.3, rr_fric=0.1, dp_nratio=0.1, dp_sratio=0.1)


def test_an_affine_field_of_balls_apart_gives_zero_stress():
    """Balls that never touch follow the cell's deformation exactly (x <- x + dt G z each step, the discrete
    solution below) and the cell reads no stress; its third edge moves by the same map."""
    rng = np.random.default_rng(2)
    position, radius = random_cloud(25, 0.3e-3, 0.5e-3, (L, L, L), rng, gap=2.5)
    sim = cell_sim(position, np.zeros_like(position), (L, L, L), radius=radius, skin=1.0e-4)
    g = np.array([40.0, -25.0, -3.0])
    sim.control.gradient = g
    steps, dt = 20000, sim.model.dt
    sim.step(steps)
    assert sim.contact_count() == 0
    grow = (1.0 + g[2] * dt) ** steps  # z_n = z_0 (1 + Gzz dt)^n
    travel = (grow - 1.0) / g[2]  # dt sum z_k = z_0 ((1 + Gzz dt)^n - 1) / Gzz

    def mapped(x):
        return np.column_stack([x[:, 0] + g[0] * x[:, 2] * travel, x[:, 1] + g[1] * x[:, 2] * travel,
                                x[:, 2] * grow])

    from tdem.lifecycle import observe, stages

    close(mapped(position), stages.ball_positions(sim), "affine positions")
    close(mapped(np.array([[0.0, 0.0, L]]))[0], sim.state.cell.edges()[2:], "third edge")
    assert np.all(sim.state.velocity.to_numpy() == 0.0)
    sums, stiffness = sim.cell_sums()
    assert np.all(sums == 0.0) and stiffness == 0.0
    assert np.all(observe.read_snapshot(sim).cell_stress == 0.0)


def test_the_list_is_the_brute_force_list_under_the_minimum_image():
    """Every pair within r_i + r_j + skin of one image, listed once, with that image's code, in a dense
    sheared cell whose offset is no multiple of a grid cell."""
    rng = np.random.default_rng(9)
    sides = np.array([9.0e-3, 8.0e-3, 7.5e-3])
    position, radius = random_cloud(300, 0.4e-3, 0.8e-3, sides, rng, gap=0.9)
    skin = 2.0e-4
    sim = cell_sim(position, np.zeros_like(position), tuple(sides), radius=radius, skin=skin)
    set_edge(sim, 3.7e-3, -1.3e-3)
    sim.rebuild()
    edges = sim.state.cell.edges()
    lx, ly, sx, sy, sz = edges
    x = sim.state.position.to_numpy()
    expected = {}
    for i in range(len(x)):
        for j in range(i + 1, len(x)):
            d = x[j] - x[i]
            kz = -np.round(d[2] / sz)
            d = d + kz * np.array([sx, sy, sz])
            kx, ky = -np.round(d[0] / lx), -np.round(d[1] / ly)
            d[0] += kx * lx
            d[1] += ky * ly
            if np.linalg.norm(d) < radius[i] + radius[j] + skin:
                expected[(i, j)] = int(kx + 1 + 3 * (ky + 1) + 9 * (kz + 1))
    slots = sim.state.slots
    used = slots.used()
    owner, partner = slots.owner.to_numpy()[:used], slots.partner.to_numpy()[:used]
    start, count = slots.start.to_numpy(), slots.count.to_numpy()
    listed = np.concatenate([np.arange(start[i], start[i] + count[i]) for i in range(len(x))])
    found = {(int(owner[k]), int(partner[k])): int(slots.image.to_numpy()[k]) for k in listed}
    assert len(listed) == len(found)  # no pair twice
    assert found == expected
    assert len({c for c in expected.values() if c != 13}) >= 8  # images across sides, edges and the top


def test_a_periodic_config_refuses_what_a_cell_cannot_have():
    text = QUICK_PERIODIC.read_text()
    with pytest.raises(ConfigError, match=r"simulation\.gravity"):
        config.load_text(text, overrides=("simulation.gravity=[0.0, 0.0, -9.81]",))
    with pytest.raises(ConfigError, match=r"specimen\.cell_width"):
        config.load_text(text, overrides=("specimen.cell_width=0.005",))
    with pytest.raises(ConfigError, match=r"caps\.kind"):
        config.load_text(text, overrides=('caps.kind="glued"',))


SETS = ["stages.3.target_strain=0.04", "output.snapshot_every=0", "output.checkpoint_every=2000"]


@pytest.fixture(scope="module")
def quick_cell(tmp_path_factory):
    """The quick cell's config with the SETS and its run folder."""
    from tdem.cli import main

    folder = tmp_path_factory.mktemp("cell")
    path = folder / "cell.toml"
    path.write_text(QUICK_PERIODIC.read_text())
    args = ["run", str(path), "--out", str(folder / "run")]
    for s in SETS:
        args += ["--set", s]
    assert main(args) == 0
    return path, folder / "run"


def test_a_small_cell_sheared_end_to_end(quick_cell):
    """The quick cell generated, consolidated to 200 kPa and sheared 4 % drained: the servo holds sigma_zz,
    the shear strain is the cell's offset over its height, the layers' porosities average to the cell's,
    and the series' stress is the Love-Weber average recomputed here from the snapshot's contacts
    (branches rebuilt from the contact points)."""
    import h5py

    _, run = quick_cell
    with h5py.File(run / "results.h5", "r") as f:
        series = f["series"]
        shear = series["stage"][()] == 3
        sigma = series["vertical_stress"][()][shear]
        assert np.all(np.abs(sigma[1:] / 200.0e3 - 1.0) < 0.02)  # the PI servo: within 1.2 % here
        step = max(int(k) for k in f["snapshots"])
        snap = f["snapshots"][str(step)]
        attrs = snap.attrs
        row = int(np.flatnonzero(series["step"][()] == step)[-1])
        height = float(attrs["cap_top_z"])
        gamma = float(attrs["cap_bottom_position"][0]) / height  # the bottom images moved +x: (-sx, -sy, 0)
        assert series["shear_strain"][row] == pytest.approx(gamma, rel=1e-12)
        assert gamma >= 0.04
        # Ten slabs of equal height, each ball and contact seen with its images above and below: their
        # mean porosity is the cell's (a slab would miss what straddles the top and bottom otherwise).
        assert np.mean(series["layer_porosity"][row]) == pytest.approx(series["porosity"][row], rel=1e-9)
        x, r = snap["position"][()], snap["radius"][()]
        pairs, force, point = snap["contact_pairs"][()], snap["contact_force"][()], snap["contact_point"][()]
        i, j = pairs[:, 0], pairs[:, 1]
        arm = point - x[i]  # r_i - overlap / 2 along the normal
        length = np.linalg.norm(arm, axis=1)
        branch = arm / length[:, None] * (r[j] - r[i] + 2.0 * length)[:, None]
        width = float(attrs["cell_width"])
        velocity = snap["velocity"][()]
        mass = 4.0 / 3.0 * np.pi * r**3 * 2650.0
        volume = width * width * height
        contact = np.einsum("ci,cj->ij", force, branch) / volume
        stress = 0.5 * (contact + contact.T) + np.einsum("n,ni,nj->ij", mass, velocity, velocity) / volume
        close(stress, series["measure_stress"][row][0], "Love-Weber stress")


def test_the_affine_field_shears_a_contact_at_its_closed_form_rate():
    """Two balls at rest, one above the other, in a cell sheared at dvx/dz = G: their relative velocity
    is G d_z along x, so the linear shear spring grows by ks G d_z dt a step (PFC's incremental law,
    model.md Formulas 2; no sliding: 1.4e-7 N against a Coulomb limit of 7.9e-4 N)."""
    r, overlap, g, steps = 1.0e-3, 1.0e-6, 50.0, 10
    sim = cell_sim([[5e-3, 5e-3, 4e-3], [5e-3, 5e-3, 4e-3 + 2 * r - overlap]], np.zeros((2, 3)), (L, L, L),
                   params=SOFT, dt=1.0e-8)
    sim.control.gradient = (g, 0.0, 0.0)
    sim.step(steps)
    kn = np.pi * 1.0e6 * r * r / (2 * r)  # rrlinear: pi E r_min^2 / (r1 + r2)
    ks = kn / 1.5
    expected = ks * g * (2 * r - overlap) * steps * sim.model.dt
    shear = sim.state.slots.shear.to_numpy()[0]
    assert abs(shear[0]) == pytest.approx(expected, rel=1e-3)
    assert abs(shear[1]) < 1e-9 * expected


def test_compare_labels_a_periodic_cell_by_its_boundary():
    """Beside a periodic cell the keys a cell has no use for (rings, caps, gravity, wall families) are the
    boundary: the label names it, and the keys that still differ."""
    from tdem.results.report import config_differences
    from tdem.results.summary import RunData

    def run(name, config):
        return RunData(path=Path(name) / "results.h5", series={}, units={}, stage_names=[], stage_seconds=[],
                       stage_steps=[], config=config, config_text="")

    free = {"ring": {"motion": "free"}, "caps": {"kind": "glued"}, "simulation": {"gravity": [0.0, 0.0, -9.81]}}
    driven = {"ring": {"motion": "driven"}, "caps": {"kind": "glued"}, "simulation": {"gravity": [0.0, 0.0, -9.81]}}
    cell = {"specimen": {"kind": "periodic"}, "caps": {"kind": "flat"}, "simulation": {"gravity": [0.0, 0.0, 0.0]}}
    runs = [run("a", free), run("b", driven), run("c", cell)]
    assert config_differences(runs) == ["free rings", "driven rings", "periodic cell"]
    seeded = {**cell, "simulation": {"gravity": [0.0, 0.0, 0.0], "seed": 2}}
    assert config_differences([run("a", free), run("c", seeded)]) == ["free rings, simulation.seed=None",
                                                                      "periodic cell, simulation.seed=2"]


def test_moving_the_balls_in_memory_keeps_every_pair_across_the_boundaries():
    """tdem.solver.reorder in a periodic cell: the balls in another memory order keep every contact,
    across the boundaries too, with its history (negated where the pair's two balls swap roles)."""
    rng = np.random.default_rng(6)
    position, radius = random_cloud(250, 0.5e-3, 0.9e-3, (L, L, L), rng, gap=1.0)
    sim = cell_sim(position, rng.normal(0.0, 0.2, position.shape), (L, L, L), radius=radius, skin=1.0e-4,
                   params=family(emod=1.0e6, fric=0.5, rr_fric=0.2))
    sim.control.gradient = GRADIENT
    sim.step(1500)

    def pairs():
        owner, partner, slot = sim.state.live_pairs()
        shear = sim.state.slots.shear.to_numpy()[slot]
        return {(min(a, b), max(a, b)): s if a < b else -s for a, b, s in zip(owner, partner, shear)}

    before = pairs()
    images = sim.state.slots.image.to_numpy()[: sim.state.slots.used()]
    assert len(before) > 15 and np.count_nonzero(images[sim.state.slots.live()] != 13) > 2
    assert sim.reorder(rng.permutation(250))
    after = pairs()
    assert after.keys() == before.keys()
    for key in before:
        assert np.array_equal(after[key], before[key]), key


def test_a_cell_continued_from_its_consolidation_is_the_same_run(quick_cell, tmp_path):
    """`--from RUN --stage consolidate`: the checkpoint holds the cell's edges, the balls' edge counts,
    each pair's image, the velocity gradient and the servo; the shear run from it is the original's,
    series and final snapshot, byte for byte."""
    import h5py

    from tdem.cli import main

    path, reference = quick_cell
    args = ["run", str(path), "--out", str(tmp_path / "from"), "--from", str(reference), "--stage", "consolidate"]
    for s in SETS:
        args += ["--set", s]
    assert main(args) == 0

    def content(out):
        with h5py.File(out / "results.h5", "r") as f:
            last = max(f["snapshots"], key=int)
            rows = {k: v[()].tobytes() for k, v in f["series"].items()}
            return rows, last, {k: v[()].tobytes() for k, v in f["snapshots"][last].items()}

    assert content(tmp_path / "from") == content(reference)
