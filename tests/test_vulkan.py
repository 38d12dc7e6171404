"""The GPU code path agrees with the CPU: the same scenes on arch=vulkan and arch=cpu.

Taichi's Vulkan backend compiles the SPIR-V a GPU runs; on these machines
Mesa's CPU driver (lavapipe, Debian's mesa-vulkan-drivers, which .ci/run
installs) executes it. Each test runs a worker process per arch (Taichi holds
one arch per process) and compares what they export. The tests skip, saying
why, where no Vulkan device exists.

Tolerances: both arches evaluate the same f64 expressions; they may round a
few operations differently (fused multiply-adds, square roots), an ulp or so
(1e-16 relative) per step, which contacts amplify. Over the short, calm runs
below the observed differences are at most about 2e-15 relative (9e-14 for the
springs of the specimen in shear); the bounds, 1e-9 of each quantity's scale,
sit four decades above that and far below any physical difference (a wrong
law term or a lost contact moves them by 1e-3 or more).

In mixed precision (simulation.precision = "mixed": the law and the loads in
f32) the same rounding differences are f32 ulps (6e-8 relative): the specimen
in shear differs by at most 7e-7 of a quantity's scale after 300 steps (the
rolling moments; positions 2e-9), and the bound there, MIXED_RTOL = 1e-5,
sits a decade above that and still two below a physical difference.
"""

import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest

import scenes
from test_determinism import box_scene_toml

# Its module fixture is computed once per test worker: keep the module on one (pytest-xdist --dist loadgroup).
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("vulkan")]
RTOL = 1e-9
MIXED_RTOL = 1e-5  # simulation.precision = "mixed" (module docstring)

PROBE = "import taichi as ti; ti.init(arch=ti.vulkan, log_level=ti.ERROR); print(ti.lang.impl.current_cfg().arch)"


@pytest.fixture(scope="module")
def vulkan():
    probe = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=300)
    if "vulkan" not in probe.stdout:
        pytest.skip("no Vulkan device here (install Debian's mesa-vulkan-drivers for Mesa's CPU driver)")
    return True


def run_cli(config_path, out, arch):
    proc = subprocess.run([sys.executable, "-m", "tdem.cli", "run", str(config_path), "--out", str(out),
                           "--set", f"simulation.arch={arch}"], capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return h5py.File(out / "results.h5", "r")


def worker_results(tmp_path, source: str, *args: str) -> dict:
    """Run the worker script ``source`` once per arch (``python worker.py ARCH OUT.npz *args``) and
    return {arch: what it saved in OUT.npz}."""
    worker = tmp_path / "worker.py"
    worker.write_text(source)
    results = {}
    for arch in ("cpu", "vulkan"):
        out = tmp_path / f"{arch}.npz"
        proc = subprocess.run([sys.executable, str(worker), arch, str(out), *args], capture_output=True, text=True,
                              timeout=1200)
        assert proc.returncode == 0, proc.stderr[-2000:]
        results[arch] = dict(np.load(out))
    return results


def assert_close(a, b, name, rtol=RTOL):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape, name
    scale = max(float(np.abs(a).max()), 1e-300)
    assert float(np.abs(a - b).max()) <= rtol * scale, f"{name}: {np.abs(a - b).max():.3e} of scale {scale:.3e}"


def test_explicit_balls_agree_with_cpu(vulkan, tmp_path):
    """A 40-ball box of six walls (friction, rolling resistance, dashpots, gravity, local damping): every
    recorded position, velocity and spin of 300 steps."""
    case = tmp_path / "box.toml"
    case.write_text(box_scene_toml(n=40, seed=5, steps=300, record_every=50))
    cpu, gpu = (run_cli(case, tmp_path / arch, arch) for arch in ("cpu", "vulkan"))
    assert gpu.attrs["arch"] == "vulkan"
    for name in ("position", "velocity", "angular_velocity"):
        assert_close(cpu["trajectory"][name][()], gpu["trajectory"][name][()], name)
    assert not np.array_equal(cpu["trajectory"]["angular_velocity"][-1], 0.0)  # contacts did act


def test_two_ball_impact_restitution_on_vulkan(vulkan, tmp_path):
    """A damped head-on impact ends at the closed-form restitution on the GPU path too."""
    beta, speed, r = 0.3, 0.1, 1.0e-3
    mass = float(scenes.sphere_mass(r))
    kn = scenes.kn_ball_ball(1.0e8, r, r)
    _, omega_d = scenes.damped_oscillator(kn, 0.5 * mass, beta)
    dt = np.pi / omega_d / 200
    case = tmp_path / "impact.toml"
    case.write_text(scenes.two_ball_toml(r, r, 3.3 * speed * dt, speed, dt=dt, steps=400, record_every=400,
                                         ball_ball=scenes.family(emod=1.0e8, dp_nratio=beta)))
    gpu = run_cli(case, tmp_path / "vulkan", "vulkan")
    v = gpu["trajectory"]["velocity"][-1]
    assert (v[1, 0] - v[0, 0]) / speed == pytest.approx(scenes.restitution(beta), rel=2.0 / 200)


TINY = scenes.tiny_specimen_toml(scenes.shear_stage(strain_rate=20.0, target_strain=0.004, stress=20.0e3,
                                                   record_every=100))

# Continue a specimen from exported arrays on one arch and export again (argv: arch, out, config, start, steps).
WORKER = textwrap.dedent("""
    import sys
    import numpy as np
    from tdem.solver import runtime
    runtime.init(sys.argv[1], precision=sys.argv[6])
    from tdem import config
    from tdem.apparatus import specimen
    cfg = config.load(sys.argv[3])
    sim, spec = specimen.build_specimen(cfg)
    sim.import_arrays(dict(np.load(sys.argv[4])))
    sim.step(int(sys.argv[5]))
    out = sim.export_arrays()
    out["facet_loads"] = sim.facet_loads()
    out["cap_state"] = np.array(sim.cap_state(specimen.CAP_TOP, specimen.CAP_BOTTOM))
    np.savez(sys.argv[2], **out)
""")


@pytest.mark.parametrize("precision, rtol", [("f64", RTOL), ("mixed", MIXED_RTOL)])
def test_specimen_continues_alike_on_vulkan(vulkan, tmp_path, precision, rtol):
    """A tiny specimen mid-shear (pebble rings free, bottom cap moving, top cap servoed, gravity) continued
    300 steps from the same state on each arch: positions, velocities, spins, contact history, ring and
    cap motion, cap loads and the servo's read-back agree, in either precision."""
    from tdem import config
    from tdem.apparatus import specimen
    from tdem.lifecycle import procedure, stages

    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    cfg = config.load(path)
    sim, spec = specimen.build_specimen(cfg)
    run = stages.Run(sim=sim, sinks=[], stage_names=("generate", "settle", "shear"), config=cfg, specimen=spec)
    stages.run_stages(run, procedure.build_stages(cfg))
    assert sim.control.rings_free and np.any(sim.control.facet_velocity[specimen.CAP_BOTTOM])
    start = tmp_path / "start.npz"
    np.savez(start, **sim.export_arrays())
    results = worker_results(tmp_path, WORKER, str(path), str(start), "300", precision)
    cpu, gpu = results["cpu"], results["vulkan"]
    assert not np.array_equal(cpu["ring_position"], np.load(start)["ring_position"])  # the rings moved
    for name in ("position", "velocity", "spin", "ring_position", "ring_velocity", "facet_point", "facet_loads",
                 "cap_state", "slots_shear", "slots_roll"):
        assert_close(cpu[name], gpu[name], name, rtol)
    assert np.array_equal(cpu["slots_active"] * scenes.listed_slots(cpu), gpu["slots_active"] * scenes.listed_slots(gpu))


# The shuffled bed of tests/test_reorder.py, 60 steps (argv: arch, out, the tests' folder).
MOVE_WORKER = textwrap.dedent("""
    import sys
    import numpy as np
    sys.path.insert(0, sys.argv[3])
    from tdem.solver import runtime
    runtime.init(sys.argv[1])
    import scenes
    from test_reorder import bed_toml
    _, sim = scenes.build(bed_toml(shuffled=True))
    sim.step(60)
    np.savez(sys.argv[2], position=sim.state.position.to_numpy(), spin=sim.state.spin.to_numpy(),
             reorders=sim.reorderer.reorders, ids=np.arange(0) if sim.state.order.ids is None else sim.state.order.ids)
""")


def test_a_shuffled_bed_is_moved_alike_on_vulkan(vulkan, tmp_path):
    """tdem.solver.reorder's count of jumps (an integer atomic) runs on the GPU path: the shuffled bed of
    tests/test_reorder.py is moved at its second rebuild (the first has no list to judge by) on both
    arches, into the same order, and its 60 steps agree."""
    results = worker_results(tmp_path, MOVE_WORKER, str(scenes.__file__).rsplit("/", 1)[0])
    cpu, gpu = results["cpu"], results["vulkan"]
    assert int(cpu["reorders"]) == int(gpu["reorders"]) == 1
    assert np.array_equal(cpu["ids"], gpu["ids"])
    for name in ("position", "spin"):
        assert_close(cpu[name], gpu[name], name)


# A sheared, shortening periodic cell of colliding balls on one arch (argv: arch, out).
PERIODIC_WORKER = textwrap.dedent("""
    import sys
    import numpy as np
    from tdem.solver import runtime
    runtime.init(sys.argv[1])
    sys.path.insert(0, sys.argv[3])
    from periodic_scenes import cell_sim, family, random_cloud
    rng = np.random.default_rng(3)
    sides = (6.5e-3, 6.5e-3, 6.5e-3)
    position, radius = random_cloud(70, 0.5e-3, 0.9e-3, sides, rng, gap=1.0)
    sim = cell_sim(position, rng.normal(0.0, 0.2, position.shape), sides, radius=radius, skin=4.0e-5,
                   damping=0.7, params=family(emod=1.0e6, fric=0.5, rr_fric=0.2, dp_nratio=0.2, dp_sratio=0.2))
    sim.control.gradient = (40.0, -20.0, -5.0)
    sim.step(1500)
    out = sim.export_arrays()
    out["cell_sums"] = sim.cell_sums()[0]
    out["rebuilds"] = np.array([sim.search.rebuild_count])
    np.savez(sys.argv[2], **out)
""")


def test_a_periodic_cell_steps_alike_on_vulkan(vulkan, tmp_path):
    """A periodic cell sheared both ways and shortening, its balls colliding and crossing the boundaries
    (images, wraps, history carried by pair key, the cell's stress sums): the same on each arch."""
    from pathlib import Path

    results = worker_results(tmp_path, PERIODIC_WORKER, str(Path(__file__).resolve().parent))
    cpu, gpu = results["cpu"], results["vulkan"]
    assert int(cpu["rebuilds"][0]) > 3 and np.abs(cpu["ball_unwrap"]).max() >= 1.0  # balls were wrapped
    for name in ("position", "velocity", "spin", "slots_shear", "slots_roll", "cell_edges", "cell_sums"):
        assert_close(cpu[name], gpu[name], name)
    for name in ("slots_partner", "slots_image", "slots_active", "ball_unwrap"):
        assert np.array_equal(cpu[name], gpu[name]), name
