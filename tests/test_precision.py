"""simulation.precision = "mixed" against "f64", against the closed forms, and on the quick case.

Mixed precision keeps positions (and the planes, rings and cell they meet) in f64 and the contact
loads, springs, velocities, spins, sizes and the law's arithmetic in f32 (tdem.solver.storage).
Taichi holds one precision per process, so every case here runs its mixed side in a process of its
own. Tolerances:

- The closed-form cases (impacts, single contacts, rolling resistance, conservation) run again
  in mixed precision with their own tolerances. Those set by the time step's truncation error
  (1/N of a contact's N = 500 steps: 2e-3 on a restitution) stay as they are: f32's rounding (6e-8
  relative an operation) stays far below them. Those that are round-off in f64 (1e-12 relative,
  about 4,500 ulps) become the same count of f32 ulps, 5.4e-4 (conftest.round_off).
- A ball drifting at 1 mm/s for 1e5 steps of 1e-6 s at 70 mm from the origin (each step moves it
  1e-9 m, an eighth of an f32 ulp of its position: plain f32 positions would not move at all) ends
  within 1e-9 m of the f64 run and of x0 + v t; the f32 velocity's rounding is 6e-8 of the
  0.1 mm travelled, 6e-12 m.
- Repeatability: a mixed run is bitwise repeatable, as an f64 one is (the gather's fixed order
  does not depend on the type).
- The quick case: another rounding is another trajectory of the same specimen (as another CPU
  model gives, docs/explanation/performance.md), so the curves agree as statistics, not bits: the
  mean difference of the stress ratio and of the volumetric strain over the shear's records is no
  larger than another seed's (a new specimen of the same statistics, run in float64 beside them),
  the peaks differ by at most 2 % or by the seeds' difference, and the dilation onset is within a
  record. On two CPU models mixed precision differed from float64 by 0.8-1.1 % of the stress
  ratio's peak and 0.9-2.7 % of the volumetric strain's range, another seed by 1.8-3.3 % and
  10-18 %: a fault of the float32 path (a lost contact force, a spring rounded away) shows as a
  difference larger than a new specimen's.
"""

import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest


HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
pytestmark = pytest.mark.slow

# The closed-form test files rerun in mixed precision (each test in them is a closed form or a
# brute-force oracle, with a tolerance it states).
CLOSED_FORMS = ("test_impacts.py", "test_laws.py", "test_rolling.py", "test_conservation.py")

DRIFT_STEPS = 100_000
DRIFT_START = (0.0351, 0.0353, 0.0702)  # [m] a ball at the top of a 70 mm specimen
DRIFT_VELOCITY = (0.6e-3, -0.8e-3, 0.0)  # [m/s] 1 mm/s

WORKER = '''
import sys
import numpy as np
sys.path.insert(0, sys.argv[3])
import scenes
from tdem.solver import runtime
runtime.init("cpu", precision=sys.argv[1])
_, sim = scenes.build(scenes.scene_toml([scenes.ball({start}, 1.0e-3, {velocity})]))
sim.step({steps})
np.savez(sys.argv[2], position=sim.state.position.to_numpy()[0], velocity=sim.state.velocity.to_numpy()[0],
         real=str(sim.state.pv.to_numpy().dtype))
'''


def test_closed_form_cases_hold_in_mixed_precision():
    env = dict(os.environ, TDEM_TEST_PRECISION="mixed")
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-n", "0", "-p", "no:cacheprovider",
                           *CLOSED_FORMS], cwd=HERE, env=env, capture_output=True, text=True, timeout=1500)
    assert done.returncode == 0, done.stdout[-4000:]
    assert " passed" in done.stdout and "failed" not in done.stdout


def drift(tmp_path, precision: str) -> dict:
    worker = tmp_path / "drift.py"
    worker.write_text(WORKER.format(start=DRIFT_START, velocity=DRIFT_VELOCITY, steps=DRIFT_STEPS))
    out = tmp_path / f"{precision}.npz"
    done = subprocess.run([sys.executable, str(worker), precision, str(out), str(HERE)], capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    return dict(np.load(out))


def test_drifting_ball_keeps_its_motion_in_mixed_precision(tmp_path):
    f64, mixed = drift(tmp_path, "f64"), drift(tmp_path, "mixed")
    assert str(f64["real"]) == "float64" and str(mixed["real"]) == "float32"  # the velocities really are f32
    exact = np.array(DRIFT_START) + np.array(DRIFT_VELOCITY) * DRIFT_STEPS * 1.0e-6
    assert np.abs(f64["position"] - exact).max() < 1e-12
    assert np.abs(mixed["position"] - f64["position"]).max() < 1e-9
    assert np.abs(mixed["position"] - exact).max() < 1e-9


REPEAT = """
import sys
import numpy as np
sys.path.insert(0, sys.argv[2])
import scenes
from test_determinism import box_scene_toml
from tdem.solver import runtime
runtime.init("cpu", precision="mixed")
_, sim = scenes.build(box_scene_toml())
sim.step(2000)
np.savez(sys.argv[1], **sim.state.to_arrays())
"""


def test_a_mixed_run_is_bitwise_repeatable(tmp_path):
    """test_determinism's pile (300 balls, friction, rolling, dashpots, ~100 rebuilds) twice in mixed
    precision, each in its own process: every state array the same, bit for bit."""
    worker = tmp_path / "repeat.py"
    worker.write_text(REPEAT)
    runs = []
    for k in range(2):
        out = tmp_path / f"run{k}.npz"
        done = subprocess.run([sys.executable, str(worker), str(out), str(HERE)], capture_output=True, text=True,
                              timeout=600)
        assert done.returncode == 0, done.stderr[-2000:]
        runs.append(dict(np.load(out)))
    assert runs[0].keys() == runs[1].keys()
    for name in runs[0]:
        assert np.array_equal(runs[0][name], runs[1][name]), f"{name} differs"


def quick_run(tmp_path, precision: str, seed: int | None = None) -> dict:
    out = tmp_path / f"{precision}-{seed}"
    more = [] if seed is None else ["--set", f"simulation.seed={seed}"]
    done = subprocess.run([sys.executable, "-m", "tdem.cli", "run", "configs/quick.toml", "--out", str(out),
                           "--set", f"simulation.precision={precision}", *more], cwd=ROOT, capture_output=True,
                          text=True, timeout=1500)
    assert done.returncode == 0, done.stderr[-2000:]
    with h5py.File(out / "results.h5", "r") as f:
        series = f["series"]
        shear = series["stage"][()] == list(series.attrs["stage_names"]).index("shear")
        return {name: series[name][()][shear] for name in ("shear_strain", "stress_ratio", "volumetric_strain")}


def test_quick_case_curves_agree_with_f64(tmp_path):
    f64, mixed, seed = quick_run(tmp_path, "f64"), quick_run(tmp_path, "mixed"), quick_run(tmp_path, "f64", 8)
    strain = f64["shear_strain"]
    assert len(strain) >= 8 and strain.max() > 0.15

    def mean_difference(run, name):
        return np.abs(np.interp(strain, run["shear_strain"], run[name]) - f64[name]).mean()

    for name in ("stress_ratio", "volumetric_strain"):
        assert mean_difference(mixed, name) <= mean_difference(seed, name), name
    peak = f64["stress_ratio"].max()
    assert abs(mixed["stress_ratio"].max() - peak) <= max(0.02 * peak, abs(seed["stress_ratio"].max() - peak))
    onset = {k: run["shear_strain"][np.argmax(run["volumetric_strain"])] for k, run in (("f64", f64), ("mixed", mixed))}
    assert abs(onset["mixed"] - onset["f64"]) <= 0.021  # one record (2 % strain) apart at most
