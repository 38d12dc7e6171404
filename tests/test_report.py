"""tdem report / summarize: summary numbers against closed-form curves, figures, bad input."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import h5py
import numpy as np
import pytest

from tdem.results import analysis, figures, report
from tdem.results.summary import (AT_COLUMNS, PLATEAU_FRACTION, contraction_plateau, dilation_onset, parse_at,
                                  peak_stress_ratio, read_run, shear_curve, summarize, summary_text, values_at,
                                  write_summary)
from tdem import cli
from tdem.lifecycle.results_file import UNITS, ResultsWriter
from tdem.lifecycle.sinks import SeriesSink

from report_helpers import C, G_PEAK, G_TURN, H0, H_STEP, PEAK, ratio, write_run


def _run_cli(capsys, *argv):
    rc = cli.main(list(argv))
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


# ----------------------------------------------------------------------------- analysis against known answers


def test_peak_and_dilation_onset_of_closed_form_curves(tmp_path):
    write_run(tmp_path)
    summary = summarize(read_run(tmp_path))
    # The recorded maximum is a sample: within half a strain step of the true
    # peak, and its value between R(G_PEAK +- h/2) and PEAK.
    assert abs(summary["peak_strain"] - G_PEAK) <= H_STEP / 2 + 1e-12
    assert float(ratio(G_PEAK + H_STEP / 2)) <= summary["peak_stress_ratio"] <= PEAK
    assert summary["peak_at_last_record"] is False
    # eps_v = C g (2 G_TURN - g) turns from contraction to dilation at G_TURN, max C G_TURN^2.
    assert abs(summary["dilation_onset_strain"] - G_TURN) <= H_STEP / 2 + 1e-12
    assert C * G_TURN**2 - C * (H_STEP / 2) ** 2 - 1e-15 <= summary["max_contraction"] <= C * G_TURN**2
    assert summary["stage_seconds"] == {"generate": 1.0, "settle": 2.0, "consolidate": 3.0, "shear": 4.0}
    assert summary["complete"] is True
    assert summary["vertical_stress_in_shear"] == [200e3, 200e3]


def test_values_at_chosen_strains_interpolate_and_flag_strains_not_reached(tmp_path):
    write_run(tmp_path, gamma_end=0.30)
    summary = summarize(read_run(tmp_path), at=(0.0512, 0.2, 0.4))
    first, second, beyond = summary["at"]
    assert first["reached"] and second["reached"] and not beyond["reached"]
    # Porosity is linear in gamma: linear interpolation is exact.
    assert first["porosity"] == pytest.approx(0.36 + 0.1 * 0.0512, abs=1e-12)
    assert first["coordination_number"] == pytest.approx(6.0 - 0.0512, abs=1e-12)
    # The stress ratio is not: the error of linear interpolation is at most h^2/8 max|R''|,
    # and |R''| <= 2 PEAK e / G_PEAK^2 (R'' = PEAK e^(1-x) (x-2) / G_PEAK^2, x = g/G_PEAK, at x = 0).
    bound = H_STEP**2 / 8 * 2 * PEAK * math.e / G_PEAK**2
    assert abs(first["stress_ratio"] - float(ratio(0.0512))) <= bound
    assert second["stress_ratio"] == pytest.approx(float(ratio(0.2)), abs=1e-12)  # on a record
    assert all(beyond[k] is None for k in AT_COLUMNS)
    assert any("40 %" in n and "not reached" in n for n in summary["notes"])
    # summary.json is strict JSON with null for what was not reached.
    json_path, _ = write_summary(summary, tmp_path / "report")
    data = json.loads(json_path.read_text())
    assert data["at"][2] == {"shear_strain": 0.4, "reached": False, **{k: None for k in AT_COLUMNS}}
    assert set(data) >= {"stage_seconds", "peak_stress_ratio", "peak_strain", "dilation_onset_strain",
                         "max_contraction", "at"}


def test_contraction_plateau_of_the_closed_form_curve(tmp_path):
    # eps_v = C g (2 G_TURN - g) is within a fraction f of its maximum C G_TURN^2 for
    # |g - G_TURN| <= G_TURN sqrt(f). Between records the chord lies below the parabola by at most
    # h^2/8 |eps_v''| = C h^2 / 4 (which narrows the band), and the recorded maximum that sets the
    # level is below the true one by at most C h^2 / 4 (which widens it); the slope at the ends is
    # at least 2 C (G_TURN sqrt(f) - h), so each end is within h^2 / (8 (G_TURN sqrt(f) - h)).
    write_run(tmp_path)
    summary = summarize(read_run(tmp_path))
    f = PLATEAU_FRACTION
    true_first, true_last = G_TURN * (1 - math.sqrt(f)), G_TURN * (1 + math.sqrt(f))
    bound = H_STEP**2 / (8 * (G_TURN * math.sqrt(f) - H_STEP))
    first, last = summary["contraction_plateau"]
    assert abs(first - true_first) <= bound and abs(last - true_last) <= bound
    text = summary_text(summary)
    assert f"within {100 * f:g} % of it from {100 * first:.1f} to {100 * last:.1f} %" in text


def test_contraction_plateau_open_at_the_end_and_absent_without_contraction():
    gamma = np.linspace(0.0, 0.1, 21)
    # Still rising at the end: the band starts where 0.01 g reaches 0.95 of 0.001 and stays open.
    first, last = contraction_plateau(gamma, 0.01 * gamma, fraction=0.05)
    assert first == pytest.approx(0.095, abs=1e-12) and last is None  # linear: interpolation is exact
    assert contraction_plateau(gamma, -0.01 * gamma) is None  # dilates from the start
    assert contraction_plateau(gamma, np.full_like(gamma, np.nan)) is None


def test_values_at_first_crossing_of_a_path_that_turns_back():
    gamma = np.array([0.0, 0.1, 0.2, 0.1, 0.0])
    value = np.array([0.0, 1.0, 2.0, 10.0, 20.0])
    (entry,) = values_at(gamma, {"v": value}, [0.15])
    assert entry["reached"] and entry["v"] == pytest.approx(1.5)


def test_shear_curve_starts_at_the_consolidated_state(tmp_path):
    write_run(tmp_path)
    curve = shear_curve(read_run(tmp_path))
    assert curve["shear_strain"][0] == 0.0
    assert curve["volumetric_strain"][0] == pytest.approx(0.0, abs=1e-15)  # H = H0 there
    assert math.isnan(curve["xi_deg"][0])  # consolidation's strain increment is not shear's
    assert curve["shear_strain"][1] == pytest.approx(H_STEP)


def test_still_contracting_has_no_dilation_onset(tmp_path):
    write_run(tmp_path, gamma_end=0.1, volumetric_fn=lambda g: 0.01 * g)
    summary = summarize(read_run(tmp_path))
    assert summary["dilation_onset_strain"] is None
    assert summary["max_contraction"] == pytest.approx(0.001)
    assert any("still contracting" in n for n in summary["notes"])


def test_principal_stresses_from_the_sphere_tensors_match_the_known_rotation(tmp_path):
    write_run(tmp_path)
    curve = shear_curve(read_run(tmp_path))
    sigma = figures._principal_stresses(curve)  # no sigma_* columns: from measure_stress
    assert np.allclose(sigma, [300e3, 150e3, 100e3], rtol=1e-12)
    psi = analysis.psi_deg(curve["measure_stress"].mean(axis=1))
    assert np.allclose(psi, curve["psi_deg"], atol=1e-9)


def test_rose_of_a_snapshot_peaks_at_the_contact_orientation():
    # Contacts whose normals lie at 30 deg from +x towards +z carry 3 N, the others 1 N.
    theta = np.radians(np.array([30.0] * 10 + [120.0] * 10 + [0.0] * 10))
    normal = np.column_stack([np.cos(theta), np.zeros_like(theta), np.sin(theta)])
    force = normal * np.r_[np.full(10, 3.0), np.ones(20)][:, None]
    n, fn = figures._contacts({"contact_force": force, "contact_normal": normal}, 0.0)
    rose = analysis.rose_diagram(n, fn)
    assert rose.bin_deg[np.argmax(rose.mean_force)] == 35.0
    assert rose.mean_force.max() == pytest.approx(3.0)


# ----------------------------------------------------------------------------- the report


def _png_size(path):
    import imageio.v3 as iio

    image = iio.imread(path)
    return image.shape[1], image.shape[0], float(image[..., :3].std())


def test_report_writes_every_figure_at_its_stated_size_and_the_summary(tmp_path):
    write_run(tmp_path, snapshots_at=(0.05, 0.15, 0.2))
    written, notes = report.report(tmp_path, at=(0.05, 0.15, 0.2))
    names = {p.name for p in written}
    assert names == {"stress_strain.png", "principal.png", "rotation.png", "roses.png", "profile.png", "slice.png",
                     "summary.json", "summary.md"}
    for p in written:
        if p.suffix == ".png":
            width, height, spread = _png_size(p)
            w_in, h_in = figures.SIZES[p.stem]
            assert (width, height) == (round(w_in * figures.DPI), round(h_in * figures.DPI)), p.name
            assert spread > 10.0, f"{p.name} looks blank"
    data = json.loads((tmp_path / "report" / "summary.json").read_text())
    # The summary's numbers are the analysis functions' on the same file.
    curve = shear_curve(read_run(tmp_path))
    peak, strain, _ = peak_stress_ratio(curve["shear_strain"], curve["stress_ratio"])
    onset, contraction, _ = dilation_onset(curve["shear_strain"], curve["volumetric_strain"])
    assert (data["peak_stress_ratio"], data["peak_strain"]) == (peak, strain)
    assert (data["dilation_onset_strain"], data["max_contraction"]) == (onset, contraction)
    md = (tmp_path / "report" / "summary.md").read_text()
    assert "0.51 / 0.53" in md and "20 % / 15 %" in md  # the paper beside ours (monotonic drained)
    assert not any("no snapshot near" in n for n in notes)


def test_bidirectional_run_gets_a_path_figure_and_no_paper_column(tmp_path):
    write_run(tmp_path, path="circle", snapshots_at=())
    written, notes = report.report(tmp_path, at=(0.05,))
    assert "path.png" in {p.name for p in written}
    assert "paper" not in (tmp_path / "report" / "summary.md").read_text().split("Notes")[0].lower()
    assert any("first crossing" in n for n in notes)
    assert any("no snapshot near" in n for n in notes)  # roses fall back to what there is


_HOLD_OPEN = """
import sys, h5py
with h5py.File(sys.argv[1], "a") as f:  # a record half written: one dataset a row ahead
    data = f["series/time"]
    data.resize(data.shape[0] + 1, axis=0)
    f.flush()
    print("ready", flush=True)
    sys.stdin.readline()
"""


def test_run_in_progress_is_reported_while_the_writer_holds_the_file(tmp_path):
    write_run(tmp_path, finished=False)
    # The writer is another process, as in a real run (HDF5 refuses a second open in one process).
    writer = subprocess.Popen([sys.executable, "-c", _HOLD_OPEN, str(tmp_path / "results.h5")],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert writer.stdout.readline().strip() == "ready"
        run = read_run(tmp_path)
        summary = summarize(run)
    finally:
        writer.communicate("done\n", timeout=30)
    assert all(len(v) == run.rows for v in run.series.values())
    assert summary["complete"] is False and "shear" not in summary["stage_seconds"]
    assert any("has not finished" in n for n in summary["notes"])
    assert summary["peak_stress_ratio"] is not None


def test_report_of_a_run_not_yet_sheared_says_what_is_missing(tmp_path, capsys):
    write_run(tmp_path, gamma_end=0.0, snapshots_at=(), finished=False)
    rc, out, err = _run_cli(capsys, "report", str(tmp_path))
    assert rc == 0
    assert "stress_strain.png not drawn: no shear records" in err
    data = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert data["peak_stress_ratio"] is None and all(not e["reached"] for e in data["at"])


def test_summarize_prints_the_numbers_of_summary_json(tmp_path, capsys):
    write_run(tmp_path)
    rc, out, _ = _run_cli(capsys, "summarize", str(tmp_path), "--at", "5,40")
    assert rc == 0
    summary = summarize(read_run(tmp_path), at=(0.05, 0.4))
    assert f"peak stress ratio {summary['peak_stress_ratio']:.3f} at shear strain " \
           f"{100 * summary['peak_strain']:.1f} %" in out
    assert "40.0 %: not reached" in out


def test_compare_labels_runs_by_their_config_differences(tmp_path, capsys):
    write_run(tmp_path / "a", fric=0.5)
    write_run(tmp_path / "b", fric=0.7)
    rc, out, err = _run_cli(capsys, "report", str(tmp_path / "a"), str(tmp_path / "b"), "--compare",
                            str(tmp_path / "cmp"))
    assert rc == 0, err
    for name in ("stress_strain.png", "principal.png", "rotation.png", "compare.json", "compare.md"):
        assert (tmp_path / "cmp" / name).is_file()
    labels = [e["label"] for e in json.loads((tmp_path / "cmp" / "compare.json").read_text())]
    assert labels == ["contact.ball_ball.fric=0.5", "contact.ball_ball.fric=0.7"]


def test_compare_with_a_lab_curve_records_the_curve_it_drew(tmp_path, capsys):
    write_run(tmp_path / "a", fric=0.5)
    write_run(tmp_path / "b", fric=0.7)
    lab = tmp_path / "my_lab.csv"
    gamma = np.linspace(0.0, 0.3, 7)
    rows = "\n".join(f"{g:.17g},{0.5 * g / (g + 0.05):.17g},{0.01 * g:.17g}" for g in gamma)
    lab.write_text("shear_strain,stress_ratio,volumetric_strain\n" + rows + "\n")
    rc, out, err = _run_cli(capsys, "report", str(tmp_path / "a"), str(tmp_path / "b"), "--compare",
                            str(tmp_path / "cmp"), "--lab", str(lab))
    assert rc == 0, err
    drawn = json.loads((tmp_path / "cmp" / "reference.json").read_text())
    expected = np.genfromtxt(lab, delimiter=",", names=True)  # read here without tdem's reader
    assert drawn["label"] == "lab curve my_lab.csv" and drawn["points"] == len(expected)
    for name in expected.dtype.names:
        np.testing.assert_array_equal(drawn["curves"][name], expected[name])
    assert "Drawn under the runs: lab curve my_lab.csv, 7 points" in (tmp_path / "cmp" / "compare.md").read_text()


# ----------------------------------------------------------------------------- bad input: exit 2, one line


def _bad(tmp_path, kind):
    if kind == "missing":
        return tmp_path / "nothing-here"
    path = tmp_path / "results.h5"
    if kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        write_run(tmp_path)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 3])
    elif kind == "not_hdf5":
        path.write_text("not an HDF5 file\n")
    elif kind == "scene":
        writer = ResultsWriter(path, config_text="", arch="cpu", stage_names=("cycle",))
        writer.append_trajectory(0.0, np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)))
        writer.close()
    return tmp_path


@pytest.mark.parametrize("kind", ["missing", "empty", "truncated", "not_hdf5", "scene"])
@pytest.mark.parametrize("command", ["report", "summarize"])
def test_bad_results_exit_2_with_one_line(tmp_path, capsys, kind, command):
    rc, out, err = _run_cli(capsys, command, str(_bad(tmp_path, kind)))
    assert rc == 2
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"tdem: {command}: ")


@pytest.mark.parametrize("at", ["", "5,x", "-5", "0", "nan", "5,,"])
def test_bad_at_values_exit_2(tmp_path, capsys, at):
    write_run(tmp_path)
    rc, _, err = _run_cli(capsys, "report", str(tmp_path), "--at", at)
    assert rc == 2 and "--at" in err and len(err.strip().splitlines()) == 1


def test_parse_at_takes_percent():
    assert parse_at("40, 5,15,20,5") == (0.05, 0.15, 0.2, 0.4)


# ----------------------------------------------------------------------------- units and snapshot_at_strain


def test_every_dataset_written_carries_a_units_attribute(tmp_path):
    write_run(tmp_path)
    with h5py.File(tmp_path / "results.h5", "r") as f:
        series = f["series"]
        assert {name: series[name].attrs["units"] for name in series} == {name: UNITS[name] for name in series}
        snap = next(iter(f["snapshots"].values()))
        assert {name: snap[name].attrs["units"] for name in snap} == {name: UNITS[name] for name in snap}
    for name in ("vertical_stress", "psi_deg", "height", "velocity", "contact_force"):
        assert UNITS[name] in ("Pa", "deg", "m", "m/s", "N")


def test_snapshot_at_strain_writes_one_snapshot_per_target_crossed(monkeypatch):
    class Measurement:
        def __init__(self, g):
            self.values, self.measure_stress = {"shear_strain": g}, np.zeros((5, 3, 3))

    class Recorder:
        measurement = None

        def update(self, run):
            pass

    class Writer:
        def append_series(self, row):
            pass

    class Run:
        stage_names = ("consolidate", "shear")

        class sim:
            class state:
                step = 0

    recorder = Recorder()
    sink = SeriesSink(Writer(), recorder, 0, snapshot_at_strain=(0.05, 0.06, 0.2))
    taken = []
    monkeypatch.setattr(sink, "_snapshot", lambda run, stage: taken.append(recorder.measurement.values["shear_strain"]))
    for stage, g in [(0, 0.0), (1, 0.02), (1, 0.04), (1, 0.07), (1, 0.1), (1, 0.19), (1, 0.21), (1, 0.25)]:
        Run.sim.state.step += 100
        recorder.measurement = Measurement(g)
        sink.record(Run, stage)
    assert taken == [0.07, 0.21]  # 0.07 passes both 0.05 and 0.06


def test_config_accepts_snapshot_at_strain_and_rejects_negative_strains():
    from tdem.config import ConfigError, load_text

    text = cli.default_config_text()
    assert load_text(text, ("output.snapshot_at_strain=[0.05,0.4]",)).output.snapshot_at_strain == (0.05, 0.4)
    assert load_text(text).output.snapshot_at_strain == ()
    with pytest.raises(ConfigError, match=r"output.snapshot_at_strain\[0\]"):
        load_text(text, ("output.snapshot_at_strain=[-0.05]",))


# ----------------------------------------------------------------------------- a real run


@pytest.mark.slow
def test_report_and_exports_of_a_small_real_run(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "tdem.cli", "run", "--out", str(out), "--set", "stages.3.target_strain=0.06",
           "--set", "output.snapshot_at_strain=[0.02, 0.04]"]
    subprocess.run(cmd, check=True, capture_output=True, timeout=600)
    result = subprocess.run([sys.executable, "-m", "tdem.cli", "report", str(out), "--at", "2,4,10"],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    for name in ("stress_strain", "principal", "rotation", "roses", "profile", "slice"):
        width, height, spread = _png_size(out / "report" / f"{name}.png")
        assert (width, height) == tuple(round(v * figures.DPI) for v in figures.SIZES[name]) and spread > 10
    data = json.loads((out / "report" / "summary.json").read_text())
    run = read_run(out)
    curve = shear_curve(run)
    assert data["peak_stress_ratio"] == peak_stress_ratio(curve["shear_strain"], curve["stress_ratio"])[0]
    assert [e["reached"] for e in data["at"]] == [True, True, False]
    assert sum(s.stage == "shear" for s in run.snapshots) >= 3  # 2 %, 4 % and the stage end
    with h5py.File(out / "results.h5", "r") as f:
        assert all("units" in f["series"][name].attrs for name in f["series"])
    result = subprocess.run([sys.executable, "-m", "tdem.cli", "export", str(out)], capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stderr
    assert (out / "results.xdmf").is_file() and (out / "snapshots.pvd").is_file() and (out / "series.csv").is_file()
