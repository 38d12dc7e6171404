"""Bitwise repeatability: same config -> same bytes; export/restore mid-run; the CLI twice.

The scene has every code path that could reorder floating-point sums: 300
polydisperse balls with random velocities falling into a pile inside a box of
6 facets (gravity 300 m/s^2 so that the pile forms within the 2000 steps),
friction, rolling resistance, dashpots, local damping, ~100 neighbour
rebuilds; at the export (step 1000) ~125 ball-ball and ~45 ball-facet
contacts are active. Equality is exact (np.array_equal), not approximate:
the engine gathers forces in a fixed order .
"""

import subprocess
import sys

import h5py
import numpy as np
import pytest

import scenes
from tdem.config import WAIT_POLICIES

HALF = 1000  # steps before the export and after it


def box_scene_toml(n=300, seed=21, steps=2 * HALF, record_every=HALF):
    rng = np.random.default_rng(seed)
    side = 10.0e-3
    position, radius = scenes.random_cloud(n, 0.4e-3, 0.8e-3, side, rng)
    velocity = rng.normal(0.0, 0.1, position.shape)
    balls = [scenes.ball(x, r, v) for x, r, v in zip(position, radius, velocity)]
    facets = [scenes.facet(f"wall{k}", point, normal) for k, (point, normal) in enumerate([
        ((0, 0, 0), (0, 0, 1)), ((0, 0, side), (0, 0, -1)), ((0, 0, 0), (1, 0, 0)),
        ((side, 0, 0), (-1, 0, 0)), ((0, 0, 0), (0, 1, 0)), ((0, side, 0), (0, -1, 0))])]
    fam = scenes.family(emod=1.0e6, fric=0.5, rr_fric=0.2, dp_nratio=0.2, dp_sratio=0.2, dp_mode=0)
    return scenes.scene_toml(balls, facets, dt=5.0e-6, gravity=(0.0, 0.0, -300.0), damping=0.3,
                             ball_ball=fam, ball_facet=scenes.family(emod=2.0e6, fric=0.3, rr_fric=0.1,
                                                                    dp_nratio=0.2, dp_sratio=0.2),
                             steps=steps, record_every=record_every)


def assert_same_arrays(a, b):
    assert a.keys() == b.keys()
    for name in a:
        assert a[name].dtype == b[name].dtype and a[name].shape == b[name].shape, name
        assert np.array_equal(a[name], b[name]), f"{name} differs"


@pytest.fixture(scope="module")
def reference_run():
    """The uninterrupted run: state arrays at HALF and at 2 HALF steps."""
    text = box_scene_toml()
    _, sim = scenes.build(text)
    sim.step(HALF)
    middle = sim.state.to_arrays()
    loads_middle = sim.facet_loads()
    sim.step(HALF)
    return dict(text=text, middle=middle, loads_middle=loads_middle, end=sim.state.to_arrays(),
                rebuilds=sim.search.rebuild_count, contacts=int(middle["slots_active"].sum()),
                facet_contacts=int(middle["facet_active"].sum()))


def test_same_config_gives_identical_state(reference_run):
    assert reference_run["contacts"] > 100 and reference_run["facet_contacts"] > 10
    assert reference_run["rebuilds"] >= 3
    _, sim = scenes.build(reference_run["text"])
    sim.step(HALF)
    assert_same_arrays(sim.state.to_arrays(), reference_run["middle"])
    assert np.array_equal(sim.facet_loads(), reference_run["loads_middle"])


def valid_slots(arrays):
    """Slot tables with the slots outside the rows' listed entries (not part of the state) zeroed."""
    out = dict(arrays)
    keep = scenes.listed_slots(arrays)
    for name in ("slots_partner", "slots_shear", "slots_roll", "slots_active"):
        mask = keep if arrays[name].ndim == 1 else keep[..., None]
        out[name] = np.where(mask, arrays[name], 0).astype(arrays[name].dtype)
    return out


def test_restore_mid_run_continues_bit_for_bit(reference_run):
    _, sim = scenes.build(reference_run["text"])
    sim.restore(reference_run["middle"])
    assert sim.time == pytest.approx(HALF * 5.0e-6, rel=1e-15)
    sim.step(HALF)
    # Every dynamic quantity identical; the slot tables compared where they hold pairs
    # (entries past a row's count are scratch left over from earlier rebuilds).
    assert_same_arrays(valid_slots(sim.state.to_arrays()), valid_slots(reference_run["end"]))


def test_checkpoint_with_per_ball_rows_continues_bit_for_bit(reference_run):
    """A checkpoint written before the list was CSR holds per-ball rows (B, S): it loads into the
    same list and continues as the uninterrupted run."""
    middle = reference_run["middle"]
    start, count = middle["slots_start"], middle["slots_count"]
    width = int(count.max()) + 2  # room past each row's count, as the per-ball tables had
    old = {k: v for k, v in middle.items() if not k.startswith("slots_")}
    old["slots_count"] = count
    for name in ("partner", "shear", "roll", "active"):
        flat = middle[f"slots_{name}"]
        rows = np.zeros((len(count), width) + flat.shape[1:], flat.dtype)
        for i in range(len(count)):
            rows[i, : count[i]] = flat[start[i]: start[i] + count[i]]
        old[f"slots_{name}"] = rows
    _, sim = scenes.build(reference_run["text"])
    sim.restore(old)
    sim.step(HALF)
    end, ref = sim.state.to_arrays(), reference_run["end"]
    for name in ("position", "velocity", "spin"):
        assert np.array_equal(end[name], ref[name]), name
    listed = scenes.listed_slots(end)
    assert np.array_equal(end["slots_shear"][listed], ref["slots_shear"][scenes.listed_slots(ref)])


def test_restore_mid_run_exports_identical_arrays(reference_run):
    """Stricter: the exported arrays, scratch slots included, are identical too, so that two
    checkpoints of the same state are the same bytes."""
    _, sim = scenes.build(reference_run["text"])
    sim.restore(reference_run["middle"])
    sim.step(HALF)
    assert_same_arrays(sim.state.to_arrays(), reference_run["end"])


def test_checkpoint_file_round_trip_continues_bit_for_bit(reference_run, tmp_path):
    """checkpoints.save_checkpoint / read_checkpoint carry the state (and its config) exactly through a file."""
    from tdem.lifecycle import checkpoints

    path = tmp_path / "state.h5"
    checkpoints.save_checkpoint(path, reference_run["middle"], config_text=reference_run["text"],
                                attrs={"meta": '{"step": 1}'})
    arrays, meta, text = checkpoints.read_checkpoint(path)
    assert text == reference_run["text"] and meta == {"step": 1}
    assert_same_arrays(arrays, reference_run["middle"])
    _, sim = scenes.build(text)
    sim.restore(arrays)
    sim.step(HALF)
    assert_same_arrays(sim.state.to_arrays(), reference_run["end"])


def test_cli_runs_are_identical(tmp_path):
    text = box_scene_toml(n=40, seed=5, steps=300, record_every=50)
    cfg = tmp_path / "case.toml"
    cfg.write_text(text)
    outs = [tmp_path / policy for policy in WAIT_POLICIES]
    # Every wait policy, the three runs at once (tdem.solver.step, tdem.solver.awake): a team of workers
    # and the helpers that keep cores awake change no result, and a team sharing the cores finishes.
    procs = [subprocess.Popen([sys.executable, "-m", "tdem.cli", "run", str(cfg), "--out", str(out),
                               "--set", f"simulation.wait_policy={policy}"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for out, policy in zip(outs, WAIT_POLICIES)]
    for proc in procs:
        _, stderr = proc.communicate(timeout=300)
        assert proc.returncode == 0, stderr
    files = [h5py.File(out / "results.h5", "r") for out in outs]
    try:
        a, *others = (f["trajectory"] for f in files)
        for b in others:
            assert set(a) == {"time", "position", "velocity", "angular_velocity"} == set(b)
            for name in a:
                assert a[name].shape == b[name].shape and a[name].dtype == b[name].dtype
                assert a[name][()].tobytes() == b[name][()].tobytes(), name
        # 300 steps recorded every 50, plus the initial state at step 0.
        assert a["time"].shape == (7,) and a["position"].shape == (7, 40, 3)
        np.testing.assert_allclose(a["time"][()], np.arange(7) * 50 * 5.0e-6, rtol=1e-12)
        initial = np.array([bl["position"] for bl in _balls(text)])
        assert np.array_equal(a["position"][0], initial)
        assert not np.array_equal(a["position"][-1], initial)
        attrs = files[0].attrs
        assert attrs["arch"] == "cpu" and attrs["tdem_version"] and "[[balls]]" in attrs["config"]
    finally:
        for f in files:
            f.close()


def _balls(text):
    from tdem import config
    return [dict(position=b.position) for b in config.load_text(text).balls]


def test_export_import_arrays_carries_radii_family_table_and_control():
    """A checkpoint of a specimen mid-generation (grown radii, frictionless table, servo velocity) resumes exactly."""
    import dataclasses

    from tdem import config as cfg_mod
    from tdem.apparatus import specimen
    from tdem.lifecycle import procedure, stages
    from tdem.cli import default_config_text

    cfg = cfg_mod.load_text(default_config_text(), ("specimen.particle_count=300", "specimen.diameter=0.02",
                                                    "specimen.mould_height=0.01"))
    cfg = dataclasses.replace(cfg, stages=cfg.stages[:1])

    def build():
        sim, spec = specimen.build_specimen(cfg)
        return sim, stages.Run(sim=sim, sinks=[], stage_names=("generate",), config=cfg, specimen=spec)

    sim, run = build()
    stage = procedure.build_stages(cfg)[0]
    stage.setup(run)
    sim.scale_ball_radii(1.05)
    sim.set_friction(sim.control.family_params * 0.5)
    sim.control.set_facet_velocity(0, np.array([0.0, 0.0, -0.01]))
    sim.control.gravity = (0.0, 0.0, -1.0)
    sim.step(50)
    saved = sim.export_arrays()
    sim.step(50)
    expected = sim.export_arrays()
    other, _ = build()
    other.import_arrays(saved)
    assert_same_arrays(valid_slots(other.export_arrays()), valid_slots(saved))
    other.step(50)
    assert_same_arrays(valid_slots(other.export_arrays()), valid_slots(expected))
