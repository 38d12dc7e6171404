"""The stage manager: runs the config's [[stages]] in order.

A stage sets the control when it starts and between step chunks, says when
it is done, and has a step budget; running out of budget is a failure
(RunFailed naming the stage, step and cause), never a silent pass. This module
holds the Run that stages and sinks share, the Stage base, the loop that runs
them and the checks between records; the stages themselves are in generation
(generate) and loading (settle, consolidate, shear), and procedure builds a
config's list of them.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from tdem.apparatus.specimen import CAP_BOTTOM, CAP_TOP
from tdem.errors import RunFailed  # stages raise it (the one error family, tdem.errors)
from tdem.solver import boundaries, laws, periodic
from tdem.solver.model import BALL_BALL, BALL_FACET, BALL_PEBBLE
from tdem.solver.simulation import Simulation


class Sink:
    """Consumes the run's records; never reaches into solver fields. Every hook is a no-op here, so a
    sink (results file, progress, rerun, frames, reporters) defines only the ones it needs."""

    checkpoint_key: str | None = None  # the name its state (save / load) has in a checkpoint; None: none
    writes_snapshots = False  # snapshot_now writes a /snapshots group (the results file's sink)
    recorder = None  # the Recorder it measures with (a checkpoint carries the Recorder's state)
    hung = False  # its close did not finish in time (tdem.lifecycle.sinks.GuardedSink)
    linger_s = 0.0  # how long it asks to stay open after the run [s] (a rerun server)

    def record(self, run: "Run", stage_index: int) -> None:
        """A record: every ``record_every`` steps of the stage and at its end."""

    def stage_end(self, run: "Run", stage_index: int) -> None:
        """The stage finished (after its last record)."""

    def snapshot_now(self, run: "Run", stage_index: int, **attrs) -> None:
        """A snapshot now, with these attributes (a stopped or failed run)."""

    def save(self) -> dict[str, np.ndarray]:
        """What the sink needs to continue from a checkpoint."""
        return {}

    def load(self, arrays: dict[str, np.ndarray]) -> None:
        """Continue from what ``save`` gave."""

    def close(self) -> None:
        """The run ended (or failed); release what the sink holds."""


@dataclass
class Run:
    """What stages and sinks share: the simulation, the specimen and where output goes.

    vertical_target [Pa]: the last consolidation target (drained shear keeps it);
    height_reference [m]: H0 at the end of consolidation; shear_start: (3,) bottom-cap
    point when shear began; shear_start_top: (3,) top-cap point then; shear_start_position:
    (B, 3) ball centres then (None before shear; the layer profile is measured from them); shear_direction [rad]; shear_signed: project on it.
    """

    sim: Simulation
    sinks: list
    stage_names: tuple[str, ...]
    config: object = None
    specimen: object = None
    vertical_target: float = 0.0
    height_reference: float | None = None
    shear_start: np.ndarray = field(default_factory=lambda: np.zeros(3))
    shear_start_top: np.ndarray = field(default_factory=lambda: np.zeros(3))
    shear_start_position: np.ndarray | None = None
    shear_direction: float = 0.0
    shear_signed: bool = True
    stage_index: int = 0
    stages: list = field(default_factory=list)
    stage_start_position: np.ndarray | None = None
    stage_seconds: list = field(default_factory=list)
    stage_steps: list = field(default_factory=list)
    last_record_step: int = -1
    stage_wall_start: float = 0.0


# A stage's stop measure counts as improved when it beats its best by this fraction.
STALL_IMPROVEMENT = 0.05


class Stage:
    """Common bookkeeping: name, budget, record interval, steps taken, stall watch.

    PROGRESS names the attributes that are the stage's own progress: a
    checkpoint saves them (``save_progress``) and ``load_progress`` puts them
    back instead of ``setup``, so a resumed stage continues where it stopped.
    """

    PROGRESS: tuple[str, ...] = ()

    def __init__(self, config):
        self.name = config.name or config.kind
        self.record_every = config.record_every
        self.budget = getattr(config, "max_steps", getattr(config, "steps", 0))
        self.config = config
        self._start = 0
        self.best: dict[str, float] = {}
        self.last_improvement = 0

    def setup(self, run: "Run") -> None:
        self._start = run.sim.state.step
        self.best = {}
        self.last_improvement = run.sim.state.step

    def save_progress(self) -> dict:
        """The stage's progress as plain values (numbers, None, numpy arrays; a servo as three numbers)."""
        out = {"_start": self._start, "last_improvement": self.last_improvement}
        out.update({f"best.{k}": v for k, v in self.best.items()})
        for name in self.PROGRESS:
            value = getattr(self, name)
            if isinstance(value, Servo):
                out[f"{name}.stress"], out[f"{name}.height"] = value.stress, value.height
                out[f"{name}.integral"] = value.integral
            else:
                out[name] = value
        return out

    def load_progress(self, run: "Run", progress: dict) -> None:
        """Continue from ``save_progress`` output (instead of ``setup``)."""
        self._start = int(progress["_start"])
        self.last_improvement = int(progress["last_improvement"])
        self.best = {k[5:]: float(v) for k, v in progress.items() if k.startswith("best.")}
        for name in self.PROGRESS:
            if f"{name}.stress" in progress:
                servo = Servo(run.config.servo)
                servo.stress, servo.height = float(progress[f"{name}.stress"]), float(progress[f"{name}.height"])
                servo.integral = float(progress.get(f"{name}.integral", 0.0))  # absent before integral action
                setattr(self, name, servo)
            elif name in progress:
                setattr(self, name, progress[name])

    def improved(self, run: "Run", key: str, value: float) -> bool:
        """Note a stop measure (lower is better); True when it beats its best by STALL_IMPROVEMENT."""
        best = self.best.get(key, math.inf)
        if math.isfinite(value) and (not math.isfinite(best) or value < (1.0 - STALL_IMPROVEMENT) * best):
            self.best[key] = value
            self.last_improvement = run.sim.state.step
            return True
        return False

    def stalled(self, run: "Run") -> str | None:
        """A cause of failure when the stop measure has not improved within the stage's stall_steps."""
        window = getattr(self.config, "stall_steps", 0)
        if not window or run.sim.state.step - self.last_improvement < window:
            return None
        best = ", ".join(f"{k} {v:.3g}" for k, v in self.best.items()) or "none measured"
        return (f"stop measure not improved by {STALL_IMPROVEMENT:.0%} on its best ({best}) over the last "
                f"{window} steps (stall_steps); {self.stop_condition()}; now {self.progress(run)}")

    def stop_condition(self) -> str:
        return "no stop condition"

    def taken(self, run: "Run") -> int:
        return run.sim.state.step - self._start

    def steps_until_update(self, run: "Run") -> int:
        return self.record_every

    def update(self, run: "Run") -> None:
        pass

    def finish(self, run: "Run") -> None:
        """Called once when the stop condition is met."""

    def progress(self, run: "Run") -> str:
        return ""

    def fraction(self, run: "Run") -> float | None:
        """How far the stage is towards its own stop target, in [0, 1] (progress bars); None if unknown."""
        return None

    def _falling(self, first_name: str, now: float, target: float) -> float | None:
        """Progress of a measure falling to `target`, on a log scale, from the first finite value seen
        (kept as attribute `first_name`)."""
        if math.isfinite(now) and not math.isfinite(getattr(self, first_name, math.inf)):
            setattr(self, first_name, now)
        return log_fraction(getattr(self, first_name, math.inf), now, target)


class CycleStage(Stage):
    """Plain time stepping for a fixed number of steps."""

    def stop_condition(self) -> str:
        return f"stops after {self.config.steps} steps"

    def steps_until_update(self, run: Run) -> int:
        return self.config.steps - self.taken(run)

    def done(self, run: Run) -> bool:
        return self.taken(run) >= self.config.steps

    def fraction(self, run: Run) -> float | None:
        return min(1.0, self.taken(run) / max(self.config.steps, 1))


def ball_positions(sim: Simulation) -> np.ndarray:
    """(B, 3) ball centres now, unwrapped in a periodic cell (what displacements are measured from)."""
    b = sim.model.ball_count
    position = sim.state.position.to_numpy()[:b]
    if not sim.model.periodic:
        return position
    return position + periodic.unwrap_offsets(sim.state.ball_unwrap.to_numpy()[:b], sim.state.cell.edges())


def check_state(sim: Simulation) -> str | None:
    """A cause of failure if any ball has a non-finite position or velocity."""
    b = sim.model.ball_count
    position = sim.state.position.to_numpy()[:b]
    velocity = sim.state.velocity.to_numpy()[:b]
    if not (np.isfinite(position).all() and np.isfinite(velocity).all()):
        bad = int(np.flatnonzero(~np.isfinite(position).all(1) | ~np.isfinite(velocity).all(1))[0])
        return f"ball {bad} has a non-finite position or velocity (time step too large or overlaps too deep?)"
    return None


# Steps between checks for a stop request (a signal): short enough to stop within a
# fraction of a second, and on absolute step multiples, so that a resumed run
# makes exactly the same sim.step calls as one never interrupted.
STOP_CHECK_STEPS = 100


class Monitor:
    """Hooks of the run's owner (tdem.lifecycle.runner): stop requests, periodic and stage-end checkpoints."""

    def poll(self, run: "Run") -> None:
        """Between step pieces; may save and raise to stop the run."""

    def recorded(self, run: "Run") -> None:
        """After each record."""

    def stage_done(self, run: "Run", stage_index: int) -> None:
        """After a stage finished and its sinks saw stage_end."""


def _advance(run: Run, count: int, monitor: Monitor) -> None:
    """``count`` steps in pieces ending on multiples of STOP_CHECK_STEPS, polling the monitor between them.

    Never after the last piece: there the stage's update is still due, and a
    checkpoint taken before it would resume past that update.
    """
    sim = run.sim
    end = sim.state.step + count
    monitor.poll(run)
    while True:
        step = sim.state.step
        piece = min(end, (step // STOP_CHECK_STEPS + 1) * STOP_CHECK_STEPS) - step
        try:
            sim.step(piece)
        except FloatingPointError as err:
            raise RunFailed(run.stages[run.stage_index].name, sim.state.step, str(err)) from None
        if sim.state.step >= end:
            return
        monitor.poll(run)


def run_stages(run: Run, stages: list, *, monitor: Monitor | None = None, resume: dict | None = None) -> None:
    """Run each stage to completion, recording every stage.record_every steps.

    resume: continue a checkpoint: ``stage_index``, ``stage_started`` (False:
    the checkpoint is a stage end and stage_index is the next stage, not set up
    yet), ``progress`` (that stage's save_progress) and ``stage_elapsed`` [s].
    The caller has already restored the simulation, the Run fields and the sinks.
    """
    sim = run.sim
    monitor = monitor or Monitor()
    run.stages = stages
    first = int(resume["stage_index"]) if resume else 0
    for index in range(first, len(stages)):
        stage = stages[index]
        run.stage_index = index
        if resume and index == first and resume["stage_started"]:
            stage.load_progress(run, resume["progress"])
            wall_start = time.perf_counter() - float(resume["stage_elapsed"])
        else:
            wall_start = time.perf_counter()
            stage.setup(run)
            run.stage_start_position = ball_positions(sim)
            if index == 0:
                _record(run, index)
                monitor.recorded(run)
        run.stage_wall_start = wall_start
        start = stage._start
        finished = stage.done(run)
        while not finished:
            taken = sim.state.step - start
            if taken >= stage.budget:
                if run.last_record_step != sim.state.step:
                    _record(run, index)  # the series ends at the failure, as for the other causes
                status = stage.progress(run)
                raise RunFailed(stage.name, sim.state.step,
                                f"stop condition not reached within its budget of {stage.budget} steps "
                                f"({stage.stop_condition()}" + (f"; now {status})" if status else ")"))
            to_record = stage.record_every - taken % stage.record_every
            chunk = max(1, min(to_record, stage.steps_until_update(run), stage.budget - taken))
            _advance(run, chunk, monitor)
            stage.update(run)
            finished = stage.done(run)
            stall = None if finished else stage.stalled(run)
            if (sim.state.step - start) % stage.record_every == 0 or finished or stall:
                cause = check_state(sim) or (run.specimen is not None and escaped(run)) or stall
                _record(run, index)
                if cause:
                    raise RunFailed(stage.name, sim.state.step, cause)
                monitor.recorded(run)
        stage.finish(run)
        run.stage_seconds.append(time.perf_counter() - wall_start)
        run.stage_steps.append(sim.state.step - start)
        for sink in run.sinks:
            sink.stage_end(run, index)
        monitor.stage_done(run, index)


def escaped(run: Run) -> str | None:
    """A cause of failure if balls left the specimen: past the ring face or the caps (none can leave a
    periodic cell)."""
    if run.specimen.periodic:
        return None
    sim, rings = run.sim, run.specimen.rings
    b = sim.model.ball_count
    x = sim.state.position.to_numpy()[:b]
    r = sim.state.radii()[:b]
    caps = sim.state.facet_point.to_numpy()
    ring_xy = sim.state.ring_position.to_numpy()[: rings.count, :2]
    ring = np.clip(np.floor(x[:, 2] / rings.height).astype(int), 0, rings.count - 1)
    radial = np.linalg.norm(x[:, :2] - ring_xy[ring], axis=1)
    out = (radial > rings.inner_radius + 0.5 * r) | (x[:, 2] < caps[CAP_BOTTOM][2] - r) \
        | (x[:, 2] > caps[CAP_TOP][2] + r)
    count = int(out.sum())
    if count:
        first = int(np.flatnonzero(out)[0])
        text = f"{count} balls left the specimen (first: ball {first} at {np.round(x[first] * 1e3, 3).tolist()} mm)"
        stack_top = rings.count * rings.height
        if x[first, 2] > stack_top:
            held = (f" plus both grip layers, {1e3 * float(sim.model.grips.thickness.sum()):.2f} mm"
                    if seats_grips(sim) else "")
            text += (f", above the ring stack (its top at {stack_top * 1e3:.2f} mm): the packing grew taller than "
                     f"the stack; raise specimen.ring_cover (now {run.config.specimen.ring_cover:g} x the mould "
                     f"height{held})")
        return text
    return None


def _record(run: Run, stage_index: int) -> None:
    for sink in run.sinks:
        sink.record(run, stage_index)
    run.last_record_step = run.sim.state.step


def cap_state(run: Run) -> tuple[float, float, float]:
    """(vertical stress on the top cap [Pa], height [m], summed top-cap contact stiffness [N/m]), or a
    periodic cell's (tdem.apparatus.cell)."""
    return run.specimen.vertical(run.sim)


class Servo:
    """Top-cap stress servo, updated every `servo.every` steps (tdem.solver.boundaries.servo_velocity)."""

    def __init__(self, config):
        self.config = config
        self.stress = 0.0
        self.height = 0.0
        self.integral = 0.0  # time integral of the stress error since the stage began [Pa s]

    def update(self, run: Run, target: float) -> None:
        self.stress, self.height, stiffness = cap_state(run)
        v, self.integral = boundaries.servo_update(self.config, target, self.stress, run.specimen.area, stiffness,
                                                   self.integral, run.sim.model.dt)
        run.specimen.set_top_velocity(run.sim, v)


def max_overlap_ratio(sim: Simulation) -> float:
    """Largest contact overlap / smaller radius over ball contacts [-]."""
    s = sim.state
    rows, partner, _ = s.live_pairs()
    if not len(rows):
        return 0.0
    pos = s.position.to_numpy()
    radius = s.radii()
    overlap = radius[rows] + radius[partner] - np.linalg.norm(pos[partner] - pos[rows], axis=1)
    return float(np.max(overlap / np.minimum(radius[rows], radius[partner])))


def preparation_params(table1: np.ndarray, cfg) -> np.ndarray:
    """The family table while expanding: Table 1 with the preparation frictions of the generate stage's
    config (ball-ball friction and rolling resistance, cap friction, ring friction; caps and rings
    without rolling resistance)."""
    params = np.array(table1, np.float64)
    params[BALL_BALL, laws.FRIC] = cfg.fric_prep
    params[BALL_BALL, laws.RR_FRIC] = cfg.rr_fric_prep
    params[BALL_FACET, laws.FRIC] = cfg.cap_fric_prep
    params[BALL_FACET, laws.RR_FRIC] = 0.0
    params[BALL_PEBBLE, laws.FRIC] = cfg.ring_fric_prep
    params[BALL_PEBBLE, laws.RR_FRIC] = 0.0
    return params


def specimen_porosity(run: Run, region: str) -> float:
    """Porosity [-] of the specimen now: ``mould``, between the caps over the whole cross-section
    (ball volumes, and any glued balls or ridge pebbles, cut by the cap planes, ball-ball overlaps
    taken off); ``spheres``, the mean of the
    five measurement spheres (the /series porosity)."""
    from tdem.results import layers, measure
    from tdem.lifecycle import observe

    snap = observe.read_snapshot(run.sim)
    bottom, top = snap.facet_point[CAP_BOTTOM], snap.facet_point[CAP_TOP]
    if run.specimen.periodic:  # the whole cell, whatever the region
        m = observe.measure_cell(snap, None, area=run.specimen.area, bottom_start=bottom, height_reference=None,
                                 direction_rad=0.0, signed=True)
        return float(m.values["porosity"])
    if region == "spheres":
        m = observe.measure_specimen(snap, None, area=run.specimen.area, specimen_radius=run.specimen.radius,
                                     cap_bottom=CAP_BOTTOM, cap_top=CAP_TOP, bottom_start=bottom,
                                     height_reference=None, direction_rad=0.0, signed=True)
        return float(m.values["porosity"])
    distance = np.linalg.norm(snap.position[snap.contact_j] - snap.position[snap.contact_i], axis=1)
    lens = measure.contact_overlap_volume(snap.radius[snap.contact_i], snap.radius[snap.contact_j], distance)
    solid_position = np.vstack([snap.position, snap.grip_position])  # glued balls and ridges are solid too
    solid_radius = np.concatenate([snap.radius, snap.grip_radius])
    return float(layers.layer_porosity(solid_position, solid_radius, bottom[2], top[2], run.specimen.area,
                                       layers=1, contact_point=snap.contact_point, contact_overlap_volume=lens)[0])


def seats_grips(sim: Simulation) -> bool:
    """Whether the generate stage holds the planes in front of the caps' grips while expanding and
    seats the grips once the packing is made (glued caps; tdem.apparatus.grips.GripGeometry.held_while_expanding)."""
    return sim.model.grips is not None and sim.model.grips.held_while_expanding


def hold_planes_before_grips(sim: Simulation, *, hold: bool) -> None:
    """Move each gripped cap's plane ``thickness`` into the specimen, in front of its glued balls
    (hold), or back to its face (release), the grips staying where they are; nothing for grips that
    are not held while expanding (ridges: tdem.apparatus.grips.GripGeometry.held_while_expanding).

    While expanding, a ball that slipped between grips would grow there and be wedged, overlapped,
    against immovable grips and the plane; with the plane in front the balls grow clear of them.
    Released once the packing is made, the generate stage's servo then seats the grips in the
    specimen (tdem.solver.boundaries.CapGrips, grip_shift).
    """
    if not seats_grips(sim):
        return
    grips = sim.model.grips
    points = sim.state.facet_point.to_numpy()
    for facet, thickness in enumerate(grips.thickness):
        if thickness > 0.0:
            step = thickness * sim.model.facet_normal[facet]
            points[facet] += step if hold else -step
            sim.control.set_grip_shift(facet, -step if hold else np.zeros(3))
    sim.state.facet_point.from_numpy(points)
    sim.check_every_plane()


def log_fraction(first: float, now: float, target: float) -> float | None:
    """Progress of a measure falling from `first` to `target`, on a log scale (ratios fall by decades)."""
    if not (math.isfinite(now) and math.isfinite(first)) or first <= 0 or now <= 0:
        return None if not math.isfinite(now) else (1.0 if now <= target else 0.0)
    if first <= target or now <= target:
        return 1.0
    return min(1.0, max(0.0, math.log(first / now) / math.log(first / target)))
