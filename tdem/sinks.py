"""Sinks: consume records (HDF5 series and snapshots, trajectory, progress).

Sinks see plain numpy (tdem.observe); none reaches into solver fields.
"""

from __future__ import annotations

import dataclasses
import sys
import threading
import time
import warnings

import numpy as np

from . import observe
from .specimen import CAP_BOTTOM, CAP_TOP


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
        if run.specimen is not None:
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


class SeriesSink:
    """Appends /series rows and writes /snapshots/<step> every `snapshot_every` steps and at stage ends."""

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
        displacement = snap.position - start if start is not None and len(start) == len(snap.position) \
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
            "ring_inner_radius": run.specimen.rings.inner_radius, "ring_height": run.specimen.rings.height,
            "cap_top_z": float(top[2]), "cap_bottom_position": snap.facet_point[CAP_BOTTOM],
            "specimen_radius": run.specimen.radius, **(extra or {}),
        })

    def close(self) -> None:
        pass


class TrajectorySink:
    """Records the listed balls' positions, velocities and spins to /trajectory."""

    def __init__(self, writer):
        self.writer = writer

    def record(self, run, stage_index: int) -> None:
        s, b = run.sim.state, run.sim.model.ball_count
        self.writer.append_trajectory(run.sim.time, s.position.to_numpy()[:b], s.velocity.to_numpy()[:b],
                                      s.spin.to_numpy()[:b])

    def close(self) -> None:
        pass


class ProgressSink:
    """One status line per record on stderr: stage, step, stage-specific progress, speed."""

    def __init__(self, stream=sys.stderr):
        self.stream = stream
        self.tty = stream.isatty()
        self._t0 = time.perf_counter()
        self._step0 = 0

    def record(self, run, stage_index: int) -> None:
        stage = run.stages[stage_index]
        now = time.perf_counter()
        step = run.sim.state.step
        rate = (step - self._step0) / (now - self._t0) if now > self._t0 else 0.0
        self._t0, self._step0 = now, step
        taken = stage.taken(run)
        line = (f"[{stage_index + 1}/{len(run.stages)} {stage.name}] step {taken}/{stage.budget} "
                f"{stage.progress(run)}  ({rate:.0f} steps/s)")
        self.stream.write(("\r" + line.ljust(110)) if self.tty else line + "\n")
        self.stream.flush()

    def stage_end(self, run, stage_index: int) -> None:
        steps, seconds = run.stage_steps[stage_index], run.stage_seconds[stage_index]
        self.stream.write(("\n" if self.tty else "") + f"[{stage_index + 1}/{len(run.stages)} "
                          f"{run.stages[stage_index].name}] done: {steps} steps in {seconds:.1f} s "
                          f"({steps / max(seconds, 1e-9):.0f} steps/s)\n")
        self.stream.flush()

    def close(self) -> None:
        pass


SERIES_SCALARS = ("stress_ratio", "vertical_stress", "volumetric_strain", "shear_strain", "psi_deg", "xi_deg")


def frame_from_record(run, recorder: Recorder):
    """A viz Frame from the recorder's snapshot and measurement (plain numpy)."""
    from . import analysis
    from .viz.frame import Frame

    snap = recorder.snapshot
    start = run.stage_start_position
    displacement = snap.position - start if start is not None and len(start) == len(snap.position) \
        else np.zeros_like(snap.position)
    normal_force = np.abs(np.einsum("ij,ij->i", snap.contact_force, snap.contact_normal))
    rose = analysis.rose_diagram(snap.contact_normal, normal_force, direction_rad=run.shear_direction)
    values = recorder.measurement.values if recorder.measurement else {}
    spec = run.specimen
    return Frame(
        step=snap.step, time=snap.time, stage=run.stage_names[run.stage_index],
        position=snap.position, radius=snap.radius, displacement=displacement, velocity=snap.velocity,
        contact_segments=np.stack([snap.position[snap.contact_i], snap.position[snap.contact_j]], axis=1),
        contact_force=normal_force, ring_position=snap.ring_position,
        ring_inner_radius=spec.rings.inner_radius, ring_height=spec.rings.height,
        cap_top_z=float(snap.facet_point[CAP_TOP][2]), cap_bottom_position=snap.facet_point[CAP_BOTTOM],
        specimen_radius=spec.radius,
        scalars={k: float(values[k]) for k in SERIES_SCALARS if k in values and np.isfinite(values[k])},
        rose_bin_deg=rose.bin_deg, rose_mean_force=rose.mean_force, rose_density=rose.density,
    )


class VizSink:
    """Feeds a rerun logger (``log``) or a PNG FrameWriter (``write``) every `every` steps."""

    def __init__(self, target, recorder: Recorder, every: int):
        self.target = target
        self.recorder = recorder
        self.every = every
        self._last = None

    def record(self, run, stage_index: int) -> None:
        step = run.sim.state.step
        if self._last is not None and step - self._last < self.every:
            return
        self._last = step
        self.recorder.update(run)
        frame = frame_from_record(run, self.recorder)
        (self.target.log if hasattr(self.target, "log") else self.target.write)(frame)

    def save(self) -> dict[str, np.ndarray]:
        return {"last": np.array([-1 if self._last is None else self._last], np.int64)}

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        last = int(arrays["last"][0])
        self._last = None if last < 0 else last

    def close(self) -> None:
        self.target.close()


CLOSE_TIMEOUT_S = 5.0


class GuardedSink:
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
        if self.dropped or not hasattr(self.inner, "stage_end"):
            return
        try:
            self.inner.stage_end(run, stage_index)
        except Exception as err:  # noqa: BLE001
            self._fail("logging", err)

    def save(self) -> dict[str, np.ndarray]:
        return self.inner.save() if hasattr(self.inner, "save") else {}

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        if hasattr(self.inner, "load"):
            self.inner.load(arrays)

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
