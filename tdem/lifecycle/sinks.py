"""Sinks: consume records (HDF5 series and snapshots, trajectory, progress).

Sinks see plain numpy (tdem.lifecycle.observe); none reaches into solver fields.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import threading
import time
import warnings

import numpy as np

from tdem.lifecycle import observe
from tdem.lifecycle.stages import Sink
from tdem.apparatus.specimen import CAP_BOTTOM, CAP_TOP


class Recorder:
    """Reads one snapshot per record and measures it once for every sink."""

    def __init__(self):
        self.step = -1
        self.snapshot: observe.Snapshot | None = None
        self.previous: observe.Snapshot | None = None
        self.measurement: observe.SpecimenMeasurement | None = None

    def update(self, run) -> None:
        if run.sim.state.step == self.step:
            return
        # Strain increments come from displacements since `previous`: keep a
        # baseline of at least half a record interval so a stage-end record a
        # few steps after the last one does not divide noise by a tiny dt.
        min_interval = run.stages[run.stage_index].record_every // 2 if run.stages else 0
        if self.snapshot is not None and (self.previous is None
                                          or run.sim.state.step - self.snapshot.step >= min_interval):
            self.previous = self.snapshot
        self.snapshot = observe.read_snapshot(run.sim)
        self.step = run.sim.state.step
        self.measurement = None
        if run.specimen is not None and run.specimen.periodic:
            self.measurement = observe.measure_cell(
                self.snapshot, self.previous, area=run.specimen.area, bottom_start=run.shear_start,
                height_reference=run.height_reference, direction_rad=run.shear_direction, signed=run.shear_signed,
                shear_start_position=run.shear_start_position)
        elif run.specimen is not None:
            self.measurement = observe.measure_specimen(
                self.snapshot, self.previous, area=run.specimen.area, specimen_radius=run.specimen.radius,
                cap_bottom=CAP_BOTTOM, cap_top=CAP_TOP,
                bottom_start=run.shear_start, height_reference=run.height_reference,
                direction_rad=run.shear_direction, signed=run.shear_signed,
                shear_start_position=run.shear_start_position, top_start=run.shear_start_top)


    def save(self) -> dict[str, np.ndarray]:
        """What the next records depend on (the last two snapshots), as arrays for a checkpoint."""
        out = {"step": np.array([self.step], np.int64)}
        for key in ("snapshot", "previous"):
            snap = getattr(self, key)
            if snap is not None:
                for f in dataclasses.fields(snap):
                    out[f"{key}.{f.name}"] = np.asarray(getattr(snap, f.name))
        return out

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        self.step = int(arrays["step"][0])
        for key in ("snapshot", "previous"):
            names = [f.name for f in dataclasses.fields(observe.Snapshot)]
            if f"{key}.step" not in arrays:
                setattr(self, key, None)
                continue
            values = {n: arrays[f"{key}.{n}"] for n in names if f"{key}.{n}" in arrays}
            values["step"], values["time"] = int(values["step"]), float(values["time"])
            setattr(self, key, observe.Snapshot(**values))
        self.measurement = None


class SeriesSink(Sink):
    """Appends /series rows and writes /snapshots/<step> every `snapshot_every` steps and at stage ends."""

    writes_snapshots = True

    def __init__(self, writer, recorder: Recorder, snapshot_every: int, *, snapshot_at_strain=()):
        self.writer = writer
        self.recorder = recorder
        self.snapshot_every = snapshot_every
        self._last_snapshot = 0
        # Shear strains [-] still waiting for their snapshot, ascending.
        self._pending_strains = sorted(float(g) for g in snapshot_at_strain)

    def record(self, run, stage_index: int) -> None:
        self.recorder.update(run)
        m = self.recorder.measurement
        row = dict(m.values)
        row["stage"] = stage_index
        row["measure_stress"] = m.measure_stress
        row.update(getattr(m, "arrays", {}))  # layer diagnostics (a bare measurement may have none)
        self.writer.append_series(row)
        step = run.sim.state.step
        # Records fall on stage-relative multiples of record_every, so test for a
        # crossing of the next multiple of snapshot_every rather than equality.
        if self.snapshot_every and step // self.snapshot_every > self._last_snapshot // self.snapshot_every:
            self._snapshot(run, stage_index)
        elif self._pending_strains and run.stage_names[stage_index] == "shear" \
                and m.values["shear_strain"] >= self._pending_strains[0]:
            self._snapshot(run, stage_index)
        if run.stage_names[stage_index] == "shear":
            # One snapshot serves every target it passed (a coarse record interval).
            gamma = m.values["shear_strain"]
            self._pending_strains = [g for g in self._pending_strains if g > gamma]

    def stage_end(self, run, stage_index: int) -> None:
        self.recorder.update(run)
        self._snapshot(run, stage_index)
        self.writer.set_attrs("series", stage_seconds=np.array(run.stage_seconds),  # wall clock [s]
                              stage_steps=np.array(run.stage_steps))

    def save(self) -> dict[str, np.ndarray]:
        return {"last_snapshot": np.array([self._last_snapshot], np.int64)}

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        self._last_snapshot = int(arrays["last_snapshot"][0])

    def snapshot_now(self, run, stage_index: int, **attrs) -> None:
        """A snapshot at the current step (on interruption), with extra attributes."""
        self.recorder.update(run)
        self._snapshot(run, stage_index, extra=attrs)

    def _snapshot(self, run, stage_index: int, extra: dict | None = None) -> None:
        step = run.sim.state.step
        if step == self._last_snapshot:
            return
        self._last_snapshot = step
        snap = self.recorder.snapshot
        start = getattr(run, "stage_start_position", None)
        displacement = snap.unwrapped() - start if start is not None and len(start) == len(snap.position) \
            else np.zeros_like(snap.position)
        top = snap.facet_point[CAP_TOP]
        grips = {"grip_position": snap.grip_position, "grip_radius": snap.grip_radius} if len(snap.grip_radius) else {}
        self.writer.write_snapshot(step, {**grips,
            "position": snap.position, "radius": snap.radius, "velocity": snap.velocity,
            "angular_velocity": snap.spin, "displacement": displacement,
            "ring_position": snap.ring_position,
            "contact_pairs": np.stack([snap.contact_i, snap.contact_j], axis=1).astype(np.int64),
            "contact_force": snap.contact_force, "contact_normal": snap.contact_normal,
            "contact_point": snap.contact_point,
        }, {
            "time": snap.time, "stage": run.stage_names[stage_index],
            **specimen_attrs(run.specimen),
            "cap_top_z": float(top[2]), "cap_bottom_position": snap.facet_point[CAP_BOTTOM],
            "specimen_radius": run.specimen.radius, **(extra or {}),
        })

    def close(self) -> None:
        pass


def specimen_attrs(spec) -> dict:
    """A snapshot's attributes of its specimen: the rings' face and height, or the periodic cell's side."""
    if spec.periodic:
        return {"cell_width": spec.width}
    return {"ring_inner_radius": spec.rings.inner_radius, "ring_height": spec.rings.height}


class TrajectorySink(Sink):
    """Records the listed balls' positions, velocities and spins to /trajectory."""

    def __init__(self, writer):
        self.writer = writer

    def record(self, run, stage_index: int) -> None:
        s, b = run.sim.state, run.sim.model.ball_count
        self.writer.append_trajectory(run.sim.time, s.position.to_numpy()[:b], s.velocity.to_numpy()[:b],
                                      s.spin.to_numpy()[:b])

    def close(self) -> None:
        pass


def format_duration(seconds: float | None) -> str:
    """``1:02:03`` / ``2:03`` for a duration [s]; ``--:--`` when unknown."""
    if seconds is None or not math.isfinite(seconds) or seconds < 0:
        return "--:--"
    total = int(round(seconds))
    hours, rest = divmod(total, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"


def eta_seconds(elapsed_s: float, fraction_start: float, fraction_now: float) -> float | None:
    """Seconds left at the mean rate since the stage began: (1 - f) elapsed / (f - f0); None before any progress."""
    gained = fraction_now - fraction_start
    if elapsed_s <= 0 or gained <= 0:
        return None
    return max(0.0, (1.0 - fraction_now) * elapsed_s / gained)


class ProgressSink(Sink):
    """One progress bar per stage on stderr (tqdm on a terminal, plain lines otherwise), then a summary.

    The bar is driven by the stage's own target (``Stage.fraction``: expansion
    increments, unbalanced ratio, stress, shear strain or path fraction), with
    the ETA at the stage's mean rate so far, steps/s since the last record and
    the stage's key numbers; in shear, gamma, tau/sigma_v, sigma_v and
    eps_v are the values of the /series row of that record (``recorder``), so
    the strain shown is the strain stored (the magnitude on bidirectional paths).
    The bar shows the furthest the stage has come: a measure that goes back for a while (an
    unbalanced ratio rising again as a released cap settles) holds it, never moves it back.

    clock: seconds, monotonic (a synthetic one in tests); tty: force the bar
    (True) or plain lines (False); default: ``stream.isatty()``.
    """

    BAR_TOTAL = 1000  # the bar counts thousandths of the stage's fraction

    def __init__(self, stream=None, *, recorder: Recorder | None = None, clock=time.perf_counter,
                 tty: bool | None = None):
        self.stream = stream if stream is not None else sys.stderr
        self.recorder = recorder
        self.clock = clock
        self.tty = bool(self.stream.isatty()) if tty is None else tty
        self._stage = None  # index of the stage the bar belongs to
        self._bar = None
        self._t_stage = self._f_stage = 0.0
        self._f_best = 0.0  # the furthest fraction of the current stage so far
        self._t_last, self._step_last = 0.0, 0
        self._t_end: float | None = None  # clock at the last stage end
        self._run = None
        self._done: list[int] = []
        self._peak: tuple[float, float] | None = None  # (stress ratio, shear strain) in shear
        self._contraction: tuple[float, float] | None = None  # (largest eps_v, shear strain there)
        self._last_ev: float | None = None
        self.lines: list[str] = []  # the plain lines written (for a caller or a test)

    def _write(self, text: str) -> None:
        self.stream.write(text)
        self.stream.flush()

    def _start_stage(self, run, stage_index: int, now: float, fraction: float) -> None:
        self._close_bar()
        self._stage = stage_index
        self._f_best = 0.0
        if self._t_end is not None:  # the stage began when the previous one ended, at fraction 0
            self._t_stage, self._f_stage = self._t_end, 0.0
        else:  # the first record seen (a run's first, or a resumed one's)
            self._t_stage, self._f_stage = now, fraction
            self._t_last, self._step_last = now, run.sim.state.step
        if self.tty:
            from tqdm import tqdm

            self._bar = tqdm(total=self.BAR_TOTAL, file=self.stream, desc=self._label(run, stage_index),
                             bar_format="{desc} {percentage:3.0f}%|{bar:20}| {postfix}", dynamic_ncols=True,
                             leave=True, mininterval=0.0)

    def _label(self, run, stage_index: int) -> str:
        return f"[{stage_index + 1}/{len(run.stages)} {run.stages[stage_index].name}]"

    def _close_bar(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def _shear_numbers(self, run, stage_index: int) -> str:
        m = self.recorder.measurement if self.recorder is not None else None
        if m is None or run.stages[stage_index].config.kind != "shear":
            return ""
        v = m.values
        gamma, ratio, sigma, ev = (v.get(k, math.nan) for k in
                                   ("shear_strain", "stress_ratio", "vertical_stress", "volumetric_strain"))
        if math.isfinite(ratio) and (self._peak is None or ratio > self._peak[0]):
            self._peak = (ratio, gamma)
        if math.isfinite(ev):
            if self._contraction is None or ev > self._contraction[0]:
                self._contraction = (ev, gamma)
            self._last_ev = ev
        return (f"gamma {100 * gamma:.2f} %  tau/sigma_v {ratio:.3f}  sigma_v {sigma / 1e3:.1f} kPa  "
                f"eps_v {100 * ev:+.2f} %")

    def record(self, run, stage_index: int) -> None:
        self._run = run
        stage = run.stages[stage_index]
        now = self.clock()
        fraction = stage.fraction(run)
        known = fraction is not None and math.isfinite(fraction)
        fraction = min(1.0, max(0.0, fraction)) if known else 0.0
        if self._stage != stage_index:
            self._start_stage(run, stage_index, now, fraction)
        if known:
            fraction = self._f_best = max(self._f_best, fraction)
        if self.recorder is not None:
            self.recorder.update(run)
        step = run.sim.state.step
        rate = (step - self._step_last) / (now - self._t_last) if now > self._t_last else None
        self._t_last, self._step_last = now, step
        eta = eta_seconds(now - self._t_stage, self._f_stage, fraction) if known else None
        numbers = self._shear_numbers(run, stage_index) or stage.progress(run)
        speed = f"{rate:.0f} steps/s" if rate is not None else "- steps/s"
        head = f"{100 * fraction:5.1f} %" if known else "    ? %"
        tail = (f"ETA {format_duration(eta)}  elapsed {format_duration(now - self._t_stage)}  {speed}  "
                f"step {step}  {numbers}")
        if self._bar is not None:
            self._bar.n = round(fraction * self.BAR_TOTAL)
            self._bar.set_postfix_str(tail, refresh=False)
            self._bar.refresh()
        else:
            line = f"{self._label(run, stage_index)} {head}  {tail}"
            self.lines.append(line)
            self._write(line + "\n")

    def stage_end(self, run, stage_index: int) -> None:
        self._run = run
        self._t_end = self.clock()
        if self._bar is not None:
            self._bar.n = self.BAR_TOTAL
            self._bar.refresh()
            self._close_bar()
        self._stage = None
        self._done.append(stage_index)
        steps, seconds = run.stage_steps[stage_index], run.stage_seconds[stage_index]
        self._write(f"{self._label(run, stage_index)} done: {steps} steps in {format_duration(seconds)} "
                    f"({steps / max(seconds, 1e-9):.0f} steps/s)\n")

    def summary(self) -> list[str]:
        """The closing lines: wall time per stage, peak tau/sigma_v, strain at dilation onset."""
        run = self._run
        if run is None or not run.stage_seconds:
            return []
        lines = ["summary:"]
        for i, seconds in enumerate(run.stage_seconds):
            lines.append(f"  {run.stages[i].name:<12} {format_duration(seconds):>8}  {run.stage_steps[i]} steps")
        lines.append(f"  {'total':<12} {format_duration(sum(run.stage_seconds)):>8}  {sum(run.stage_steps)} steps")
        if self._peak is not None:
            lines.append(f"  peak tau/sigma_v {self._peak[0]:.3f} at gamma {100 * self._peak[1]:.2f} %")
        if self._contraction is not None:
            ev, gamma = self._contraction
            if self._last_ev is not None and self._last_ev < ev:
                lines.append(f"  dilation onset (largest contraction, eps_v {100 * ev:.2f} %) "
                             f"at gamma {100 * gamma:.2f} %")
            else:
                lines.append(f"  still contracting at the end (eps_v {100 * ev:.2f} %): no dilation onset")
        return lines

    def close(self) -> None:
        self._close_bar()
        lines = self.summary()
        if lines:
            self._write("\n".join(lines) + "\n")
        self._run = None


SERIES_SCALARS = ("stress_ratio", "vertical_stress", "shear_stress", "volumetric_strain", "shear_strain", "psi_deg",
                  "xi_deg", "porosity", "coordination_number", "sigma_1", "sigma_3")


def frame_from_record(run, recorder: Recorder):
    """A viz Frame from the recorder's snapshot and measurement (plain numpy)."""
    from tdem.results import analysis
    from tdem.viz.frame import Frame

    snap = recorder.snapshot
    start = run.stage_start_position
    displacement = snap.unwrapped() - start if start is not None and len(start) == len(snap.position) \
        else np.zeros_like(snap.position)
    normal_force = np.abs(np.einsum("ij,ij->i", snap.contact_force, snap.contact_normal))
    rose = analysis.rose_diagram(snap.contact_normal, normal_force, direction_rad=run.shear_direction)
    values = recorder.measurement.values if recorder.measurement else {}
    spec = run.specimen
    position, starts, ends = snap.position, snap.position[snap.contact_i], snap.position[snap.contact_j]
    if spec.periodic:  # a partner may be an image across a boundary; the cell is drawn centred on the z axis
        ends = 2.0 * snap.contact_point - starts
        centre = np.array([0.5 * spec.width, 0.5 * spec.width, 0.0])
        position, starts, ends = position - centre, starts - centre, ends - centre
    rings = spec.rings
    return Frame(
        step=snap.step, time=snap.time, stage=run.stage_names[run.stage_index],
        position=position, radius=snap.radius, displacement=displacement, velocity=snap.velocity,
        contact_segments=np.stack([starts, ends], axis=1), periodic=spec.periodic,
        contact_force=normal_force, ring_position=snap.ring_position,
        ring_inner_radius=rings.inner_radius if rings else spec.radius,
        ring_height=rings.height if rings else 0.1 * spec.mould_height,
        cap_top_z=float(snap.facet_point[CAP_TOP][2]), cap_bottom_position=snap.facet_point[CAP_BOTTOM],
        specimen_radius=spec.radius,
        scalars={k: float(values[k]) for k in SERIES_SCALARS if k in values and np.isfinite(values[k])},
        rose_bin_deg=rose.bin_deg, rose_mean_force=rose.mean_force, rose_density=rose.density,
        grip_position=snap.grip_position, grip_radius=snap.grip_radius,
    )


class VizSink(Sink):
    """Feeds a rerun logger (``log``) or a PNG FrameWriter (``write``) every `every` steps.

    every_record: a logger with ``log_series`` also gets the series of every
    record (a few scalars, cheap), the heavy 3-D frame only every `every` steps.
    """

    def __init__(self, target, recorder: Recorder, every: int, *, every_record: bool = False):
        self.target = target
        self.recorder = recorder
        self.every = every
        self.every_record = every_record and hasattr(target, "log_series")
        self._last = None

    def record(self, run, stage_index: int) -> None:
        step = run.sim.state.step
        due = self._last is None or step - self._last >= self.every
        if not (due or self.every_record):
            return
        self.recorder.update(run)
        if self.every_record and not due:
            values = self.recorder.measurement.values if self.recorder.measurement else {}
            self.target.log_series(step, run.sim.time, run.stage_names[stage_index], values)
            return
        self._last = step
        frame = frame_from_record(run, self.recorder)
        if hasattr(self.target, "log"):
            if self.every_record:
                values = self.recorder.measurement.values if self.recorder.measurement else {}
                self.target.log(frame, series=False)
                self.target.log_series(step, run.sim.time, run.stage_names[stage_index], values)
            else:
                self.target.log(frame)
        else:
            self.target.write(frame)

    def save(self) -> dict[str, np.ndarray]:
        return {"last": np.array([-1 if self._last is None else self._last], np.int64)}

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        last = int(arrays["last"][0])
        self._last = None if last < 0 else last

    def close(self) -> None:
        self.target.close()


CLOSE_TIMEOUT_S = 5.0


class GuardedSink(Sink):
    """A sink that cannot fail the run: an error drops it with one warning; closing is bounded in time.

    For visualisation sinks (rerun, PNG frames): a viewer that dies, a full
    disk under frames/ or a listener that never answers must not cost the
    physics or the results file. ``hung`` is True when a close did not finish
    within ``close_timeout_s`` (its thread is left behind; the CLI then ends the
    process without waiting for it).
    """

    def __init__(self, inner, label: str, *, close_timeout_s: float = CLOSE_TIMEOUT_S):
        self.inner = inner
        self.label = label
        self.close_timeout_s = close_timeout_s
        self.dropped = False
        self.hung = False

    def _fail(self, what: str, err: BaseException) -> None:
        warnings.warn(f"{self.label}: {what} failed ({type(err).__name__}: {err}); dropped it, the run goes on",
                      RuntimeWarning, stacklevel=3)
        self.dropped = True
        self.close()

    def record(self, run, stage_index: int) -> None:
        if self.dropped:
            return
        try:
            self.inner.record(run, stage_index)
        except Exception as err:  # noqa: BLE001 - any sink error is the sink's, not the run's
            self._fail("logging", err)

    def stage_end(self, run, stage_index: int) -> None:
        if self.dropped:
            return
        try:
            self.inner.stage_end(run, stage_index)
        except Exception as err:  # noqa: BLE001
            self._fail("logging", err)

    def save(self) -> dict[str, np.ndarray]:
        return self.inner.save()

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        self.inner.load(arrays)

    @property
    def recorder(self):
        return self.inner.recorder

    @property
    def linger_s(self) -> float:
        """A dropped sink lingers for nothing; else what its target (a rerun logger) asks for."""
        return 0.0 if self.dropped else float(getattr(getattr(self.inner, "target", None), "linger_s", 0.0) or 0.0)

    def close(self) -> None:
        if getattr(self, "_closed", False):
            return
        self._closed = True
        errors: list[BaseException] = []

        def target():
            try:
                self.inner.close()
            except BaseException as err:  # noqa: BLE001
                errors.append(err)

        thread = threading.Thread(target=target, name=f"close {self.label}", daemon=True)
        thread.start()
        thread.join(self.close_timeout_s)
        if thread.is_alive():
            self.hung = True
            warnings.warn(f"{self.label}: closing did not finish within {self.close_timeout_s:g} s "
                          "(a viewer that never answers?); left it behind", RuntimeWarning, stacklevel=2)
        elif errors and not self.dropped:
            warnings.warn(f"{self.label}: closing failed ({type(errors[0]).__name__}: {errors[0]})",
                          RuntimeWarning, stacklevel=2)
