"""simulation.wait_policy = "spin" (tdem.solver.step.team_kernel): a team of CPU workers runs a run of
steps in one launch and gives the same results, bit for bit, as one parallel loop a phase.

Each ball's work, each ring's and each boundary's is the same whichever worker does it, and the
maxima the rebuild check reads are exact, so any difference at all is a fault of the team (a
phase begun before the last one ended, a chunk done twice or never): it would show in the first
steps, and in 300 steps of a sheared specimen it moves positions by far more than an ulp.
"""

import numpy as np
import pytest

from tdem.solver import step

from periodic_scenes import cell_sim, random_cloud
from test_periodic import L, scenes_family


def _assert_same(a: dict, b: dict):
    assert a.keys() == b.keys()
    for name in a:
        assert np.asarray(a[name]).tobytes() == np.asarray(b[name]).tobytes(), name


@pytest.mark.parametrize("rings, motion", [("pebble", "free"), ("smooth", "free"), ("pebble", "driven")])
def test_a_team_shears_a_specimen_as_the_loops_do(rings, motion):
    """A tiny specimen mid-shear (glued caps, rings free or driven, the top cap servoed) continued 300
    steps from one state by each policy: every exported array and the loads on the caps agree bit for bit."""
    from test_vulkan import TINY
    from tdem import config
    from tdem.lifecycle import procedure, stages
    from tdem.apparatus import specimen

    overrides = (f"ring.kind={rings}", f"ring.motion={motion}")
    cfg = config.load_text(TINY, overrides=overrides + ("simulation.wait_policy=passive",))
    sim, spec = specimen.build_specimen(cfg)
    run = stages.Run(sim=sim, sinks=[], stage_names=("generate", "settle", "shear"), config=cfg, specimen=spec)
    stages.run_stages(run, procedure.build_stages(cfg))
    start = sim.export_arrays()
    results = {}
    for policy in ("passive", "spin"):
        other, _ = specimen.build_specimen(config.load_text(TINY, overrides=overrides +
                                                            (f"simulation.wait_policy={policy}",)))
        assert other.team == (step.team_size() if policy == "spin" and step.team_ready() else 0)
        other.import_arrays(start)
        if motion == "driven":  # the shear stage over, its drive is off: each ring moves at its own speed
            rings = other.model.ring_count
            other.control.rings_free = False
            other.control.set_ring_drive(np.outer(np.linspace(0.0, 0.02, rings), (1.0, 0.5, 0.0)))
        other.step(300)
        out = other.export_arrays()
        out["facet_loads"] = other.facet_loads()
        out["cap_state"] = np.array(other.cap_state(specimen.CAP_TOP, specimen.CAP_BOTTOM))
        results[policy] = out
    assert not np.array_equal(results["spin"]["position"], start["position"])
    assert not np.array_equal(results["spin"]["ring_position"], start["ring_position"])  # the rings moved
    _assert_same(results["passive"], results["spin"])


def test_a_team_steps_a_sheared_periodic_cell_as_the_loops_do():
    """A colliding cloud in a cell sheared by an affine field, 2,000 steps by each policy (rebuilds and
    the cell's wrap included): the same bits."""
    rng = np.random.default_rng(4)
    position, radius = random_cloud(120, 0.5e-3, 1.0e-3, (L, L, L), rng, gap=1.0)
    velocity = rng.normal(0.0, 0.1, position.shape)
    results = {}
    for policy in ("passive", "spin"):
        sim = cell_sim(position, velocity, (L, L, L), radius=radius, dt=1.0e-7, skin=1.0e-4, params=scenes_family(),
                       wait_policy=policy)
        sim.control.gradient = (20.0, -10.0, -2.0)
        sim.step(4000)
        assert sim.contact_count() > 0 and sim.search.rebuild_count > 1
        results[policy] = sim.export_arrays()
    _assert_same(results["passive"], results["spin"])


def test_the_probe_finds_the_pool_runs_a_team_at_once():
    """On x86-64 Linux's CPU every worker of Taichi's pool sees the others arrive (the probe team_ready
    runs); a team is never larger than the pool."""
    import platform
    import sys

    if not (sys.platform.startswith("linux") and platform.machine() == "x86_64"):
        assert not step.team_ready()
        return
    assert step.team_ready()
    import taichi as ti
    assert step.team_size() == ti.lang.impl.current_cfg().cpu_max_num_threads
