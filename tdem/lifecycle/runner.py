"""The life of one ``tdem run``: checks, lock, results file, sinks, checkpoints, signals, resume.

Order: every check (config, flags, output folder, specimen, time
step) passes before the first byte is written; then the folder is locked, an
earlier run's files are removed (``--overwrite``), and the results file is
created. Checkpoints (``DIR/checkpoints``) hold the whole run: the simulation
(``Simulation.export_arrays``), the Run fields the stages share, each stage's
own progress, the record state of the sinks and where /series stood, so that
``--resume`` continues bit for bit and ``--from DIR --stage NAME`` starts a new
run from the end of a stage of another.

Checkpoint files: ``step-<step>.h5`` every ``output.checkpoint_every`` steps
and on interruption (the last two kept), ``stage-<index>-<name>.h5`` at each
stage end (all kept: one per stage). Each is written to ``.tmp`` and renamed.
"""

from __future__ import annotations

import math
import shlex
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tdem.config import Config, ConfigError, effective_toml, load_text
from tdem.config.tables import as_raw
from tdem.errors import RunFailed, StopRun
from tdem.lifecycle import folders
from tdem.lifecycle.signals import Interrupted, Interrupts
from tdem.lifecycle.checkpoints import (Checkpointer, config_disagreements, differences, latest_checkpoint,
                                   read_checkpoint, restore_run, stage_checkpoint, stage_checkpoints)
from tdem.lifecycle.folders import BadInput, OutputError

# dt above this fraction of sqrt(m/k) of the smallest ball on the stiffest
# contact is refused without --force: at 0.49 settling never converges;
# the paper's dt = 1e-6 s is 0.15 of it.
SAFE_DT_FRACTION = 0.3
# Inertial number I = rate d sqrt(rho / sigma) above which shear is not quasi-static (GDR MiDi 2004).
QUASI_STATIC_INERTIAL_NUMBER = 1.0e-3


@dataclass
class Options:
    """What ``tdem run`` was asked for, beyond the config."""

    out: Path
    overwrite: bool = False
    force: bool = False
    resume: bool = False
    from_dir: Path | None = None
    from_stage: str | None = None
    viz_overrides: tuple[str, ...] = ()  # the viz flags as viz.* overrides (applied on --resume too)
    reporters: tuple = ()  # tdem.Reporter instances (the Python API's), after the built-in sinks
    progress: bool = True  # the progress lines on stderr


# ----------------------------------------------------------------------------
# Guards that run before anything is written


def check_timestep(config: Config, sim, spec, *, force: bool) -> None:
    from tdem.solver.model import critical_timestep

    critical = critical_timestep(sim.model, spec.initial_scale if spec is not None else 1.0)
    dt = config.simulation.dt
    if dt > SAFE_DT_FRACTION * critical:
        text = (f"simulation.dt: {dt:g} s is {dt / critical:.2f} of the critical time step {critical:.3g} s "
                f"(the smallest ball at its final size on the stiffest contact family); above "
                f"{SAFE_DT_FRACTION:g} of it ({SAFE_DT_FRACTION * critical:.3g} s) stages do not converge")
        if not force:
            raise ConfigError([text + "; lower it or give --force"])
        print(f"tdem: warning (--force): {text}", file=sys.stderr)


def inertial_warnings(config: Config, spec) -> list[str]:
    """A warning per shear stage whose inertial number exceeds QUASI_STATIC_INERTIAL_NUMBER."""
    if spec is None:
        return []
    warnings = []
    diameter = 2.0 * float(np.mean(spec.target_radius))
    density = config.specimen.density
    stress = 0.0
    for i, stage in enumerate(config.stages):
        if stage.kind == "consolidate":
            stress = stage.stress
        if stage.kind == "shear":
            sigma = stage.stress or stress or 1.0e5
            number = stage.strain_rate * diameter * math.sqrt(density / sigma)
            if number > QUASI_STATIC_INERTIAL_NUMBER:
                warnings.append(f"stages[{i}] (shear): inertial number I = rate d sqrt(rho / sigma) = "
                                f"{number:.2g} at {stage.strain_rate:g} /s (d {diameter * 1e3:.2f} mm, "
                                f"sigma {sigma / 1e3:g} kPa) is above {QUASI_STATIC_INERTIAL_NUMBER:g}: "
                                f"the shear is not quasi-static (below "
                                f"{stage.strain_rate * QUASI_STATIC_INERTIAL_NUMBER / number:.2g} /s it would be)")
    return warnings


# ----------------------------------------------------------------------------
# The run


def frame_color_range(config: Config, spec, color_by: str) -> tuple[float, float]:
    """The colour-bar range of live frames [m or m/s], fixed for the whole run so frames compare.

    viz.color_range when given; otherwise the bottom cap's travel (largest target
    strain or path amplitude x mould height) for displacement, its speed (largest
    strain rate x mould height) for velocity: the scale of the shear that every
    frame of an animation shares.
    """
    lo, hi = config.viz.color_range
    if hi > lo:
        return float(lo), float(hi)
    shears = [s for s in config.stages if s.kind == "shear"]
    height = spec.mould_height if spec is not None else 1.0
    if color_by == "velocity":
        rate = max((s.strain_rate for s in shears), default=1.0)
        return 0.0, rate * height
    strain = max((s.target_strain if s.path == "monotonic" else 2.0 * s.amplitude for s in shears), default=0.1)
    return 0.0, strain * height


def frame_force_range(config: Config, spec) -> tuple[float, float] | None:
    """The normal-force range [N] of live force frames and rerun's force network, fixed for the whole run.

    viz.force_range when given; otherwise 0 to 4 sigma d^2, sigma the largest
    stage stress of the config and d the mean diameter of the specimen's balls
    (tdem.viz.frames.force_range_for_stress). None without a specimen.
    """
    if spec is None:
        return None
    from tdem.viz.frames import config_force_range

    return config_force_range(config, 2.0 * float(np.mean(spec.target_radius)))


def _viz_sinks(config, out: Path, spec, recorder, *, rrd_name: str) -> list:
    """rerun and PNG-frame sinks from ``config.viz`` (the flags are viz.* overrides), each guarded."""
    from tdem.lifecycle.sinks import GuardedSink, VizSink

    viz = config.viz
    sinks = []
    force_range = frame_force_range(config, spec)
    if viz.rerun != "none":
        try:
            from tdem.viz.rerun_log import RerunLogger

            logger = RerunLogger(out, mode=viz.rerun, url=viz.rerun_url or None, port=viz.rerun_port,
                                 color_by=viz.color_by, forces=viz.forces, specimen_radius=spec.radius,
                                 specimen_height=spec.mould_height, filename=rrd_name,
                                 serve_linger_s=viz.serve_linger, force_range=force_range,
                                 # the frames' fixed particle range too (rerun's "stage" colouring has none)
                                 color_range=frame_color_range(config, spec, viz.color_by)
                                 if viz.color_by in ("displacement", "velocity") else None)
        except Exception as err:  # noqa: BLE001 - a viewer problem never stops the run
            print(f"tdem: warning: rerun logging could not start ({type(err).__name__}: {err}); "
                  "running without it", file=sys.stderr)
        else:
            print(f"tdem: rerun {logger.mode} -> {logger.path}", file=sys.stderr)
            sink = GuardedSink(VizSink(logger, recorder, viz.log_every, every_record=True), "rerun")
            sink.checkpoint_key = "rerun"
            sinks.append(sink)
    if viz.frame_every:
        from tdem.viz.frames import FrameWriter

        # Frames colour by a per-particle field; "stage" colouring is rerun's only.
        frame_color = viz.color_by if viz.color_by in ("displacement", "velocity") else "displacement"
        frames = FrameWriter(out, every=1, resolution=tuple(viz.resolution), color_by=frame_color,
                             views=viz.frame_views, color_range=frame_color_range(config, spec, frame_color),
                             force_range=force_range, forces=viz.frame_forces, height=spec.mould_height)
        sink = GuardedSink(VizSink(frames, recorder, viz.frame_every), "PNG frames")
        sink.checkpoint_key = "frames"
        sinks.append(sink)
    return sinks


def linger(sink, interrupts: Interrupts) -> None:
    """Keep a ``serve`` recording up after the run so a late viewer still gets all of it.

    The run is complete and its files closed; Ctrl-C (or any stop signal) ends the wait early.
    """
    target = sink.inner.target
    seconds = sink.linger_s
    try:
        target.flush()
    except Exception:  # noqa: BLE001 - the viewer's problem, not the run's
        pass
    print(f"tdem: still serving the recording at {target.url} for {seconds:g} s (viz.serve_linger); "
          f"watch it with: rerun {target.url} ; Ctrl-C stops serving", file=sys.stderr)
    end = time.monotonic() + seconds
    while time.monotonic() < end and interrupts.pending is None:
        time.sleep(0.2)
    interrupts.pending = None


@dataclass
class Outcome:
    """How a run ended: its exit code; ``failure`` the RunFailed of a failed run (code 1);
    ``stopped`` a reporter's reason for a run it stopped (code 0); ``steps`` taken in all."""

    code: int
    hung_sinks: bool = False
    failure: RunFailed | None = None
    stopped: str | None = None
    steps: int = 0


def execute(config: Config, options: Options, interrupts: Interrupts, state: dict) -> Outcome:
    """Run (or resume, or continue --from) after the config and flags passed their checks.

    ``state["lock"]`` is set once the folder is ours, so the caller knows where error.log may go.
    """
    out = options.out
    source = None  # (arrays, meta, config) of the checkpoint to continue from
    if options.resume:
        folders.check_existing_run(out)
        owner = folders.lock_owner(out)
        if owner is not None:
            raise OutputError(f"{out}: in use by a running tdem (process {owner})")
        path = latest_checkpoint(out)
        if path is None:
            raise OutputError(f"{out}: no checkpoint to resume from (in {out / folders.CHECKPOINT_DIR})")
        arrays, meta, text = read_checkpoint(path)
        config = load_text(text, options.viz_overrides)
        source = (arrays, meta)
        if meta["stage_index"] >= len(config.stages):
            print(f"tdem: {out}: the run is complete (checkpoint {path.name}); nothing to resume")
            return Outcome(0)
    else:
        folders.check_new_run(out, overwrite=options.overwrite)
        if options.from_dir is not None:
            source = _from_source(config, options)

    with Interrupts.held():  # a signal now is delivered after the import, as Interrupted (Taichi loads here)
        from tdem.apparatus import cell, specimen
        from tdem.lifecycle import procedure, results_file, sinks as sink_types, stages
        from tdem.lifecycle.reporters import ReporterSink
        from tdem.solver import awake, runtime, simulation

    arch = runtime.init(config.simulation.arch, precision=config.simulation.precision)
    stage_list = procedure.build_stages(config)
    names = tuple(s.name for s in stage_list)
    if config.specimen is not None:
        try:
            build = cell.build_cell if config.specimen.kind == "periodic" else specimen.build_specimen
            sim, spec = build(config)
        except ValueError as err:  # e.g. more balls than the mould can hold
            raise ConfigError([f"specimen: {err}"]) from None
    else:
        sim, spec = simulation.from_config(config), None
    check_timestep(config, sim, spec, force=options.force or options.resume)
    for text in inertial_warnings(config, spec):
        print(f"tdem: warning: {text}", file=sys.stderr)

    # Every check passed: from here on this run writes.
    interrupts.running = True
    lock = folders.RunLock(out)
    lock.acquire()
    state["lock"] = lock
    if not options.resume and options.overwrite:
        removed = folders.remove_run_files(out)
        if removed:
            print(f"tdem: --overwrite: removed the earlier run's {', '.join(removed)} from {out}", file=sys.stderr)
    config_text = effective_toml(config)
    try:
        writer = results_file.ResultsWriter(out / folders.RESULTS_NAME, config_text=config_text, arch=arch,
                                            precision=config.simulation.precision, stage_names=names,
                                            append=options.resume)
    except OSError as err:
        raise OutputError(f"{out / folders.RESULTS_NAME}: cannot open it for writing ({err}); "
                          "is another program holding it open?") from None
    recorder = sink_types.Recorder() if spec is not None else None
    sinks: list = [sink_types.ProgressSink(recorder=recorder)] if options.progress else []
    reporting = ReporterSink(options.reporters, recorder) if options.reporters else None
    run = None
    outcome = Outcome(0)
    finished = False  # the stages ran to an outcome (no internal error on the way)
    try:
        if spec is not None:
            series = sink_types.SeriesSink(writer, recorder, config.output.snapshot_every,
                                           snapshot_at_strain=config.output.snapshot_at_strain)
            series.checkpoint_key = "series"
            sinks.append(series)
            step = int(source[1]["step"]) if source else 0
            rrd = "tdem.rrd" if not options.resume else f"tdem.{step}.rrd"
            sinks += _viz_sinks(config, out, spec, recorder, rrd_name=rrd)
        elif config.output.trajectory:
            sinks.append(sink_types.TrajectorySink(writer))
        if reporting is not None:
            sinks.append(reporting)  # last: the results file has each record before a reporter sees it
        run = stages.Run(sim=sim, sinks=sinks, stage_names=names, config=config, specimen=spec)
        run.stages = stage_list
        resume = None
        if source is not None:
            arrays, meta = source
            if options.resume:
                writer.truncate(meta["series_rows"], meta["trajectory_rows"], meta["snapshots"])
            else:
                _copy_history(writer, options.from_dir, meta, options.from_stage)
            resume = restore_run(run, arrays, meta)
        checkpointer = Checkpointer(out, writer, config_text, config.output.checkpoint_every, interrupts,
                                    reporting=reporting)
        if source is not None:
            checkpointer.last_step = int(source[1]["step"])
        try:
            with awake.kept_awake(config.simulation.wait_policy, arch):
                stages.run_stages(run, stage_list, monitor=checkpointer, resume=resume)
        except RunFailed as err:
            err.snapshot_kept = _snapshot_failure(run, err)
            err.results = out / folders.RESULTS_NAME
            outcome = Outcome(1, failure=err)
        except StopRun as stop:
            writer.set_attrs(stopped_by=stop.reason)
            print(f"tdem: stopped by a reporter in stage {names[run.stage_index]!r} at step {sim.state.step}: "
                  f"{stop.reason}", file=sys.stderr)
            outcome = Outcome(0, stopped=stop.reason)
        except Interrupted as stop:
            stage = names[run.stage_index] if run.stage_index < len(names) else "-"
            print(f"\ntdem: {stop} received: stopped in stage {stage!r} at step {sim.state.step}; results so far "
                  f"in {out / folders.RESULTS_NAME}, checkpoint {checkpointer.last_path}", file=sys.stderr)
            print(f"tdem: resume with: tdem run --resume {shlex.quote(str(out))}", file=sys.stderr)
            outcome = Outcome(stop.code)
        finished = True
    finally:
        lingering = [sink for sink in sinks if finished and outcome.code == 0 and sink.linger_s > 0]
        for sink in sinks:
            if sink in lingering:
                continue
            try:
                sink.close()
            except Exception as err:  # noqa: BLE001 - closing one sink must not skip the results file
                print(f"tdem: warning: closing {type(sink).__name__} failed ({type(err).__name__}: {err})",
                      file=sys.stderr)
            outcome.hung_sinks |= sink.hung
        writer.close()
        lock.release()
    outcome.steps = int(sim.state.step)
    if outcome.code == 0:
        print(f"tdem: done, {sim.state.step} steps; results in {out / folders.RESULTS_NAME}")
    for sink in lingering:
        linger(sink, interrupts)
        sink.close()
        outcome.hung_sinks |= sink.hung
    return outcome


def _snapshot_failure(run, err: RunFailed) -> bool:
    """A snapshot of the state a run failed in (attribute ``failure``: the message), so that
    `tdem render` and the viewers show what went wrong; none for a state that is not finite.
    Returns whether one was written."""
    from tdem.lifecycle import stages

    snapshots = [sink for sink in run.sinks if sink.writes_snapshots]
    if not snapshots or stages.check_state(run.sim) is not None:
        return False
    for sink in snapshots:
        sink.snapshot_now(run, run.stage_index, failure=str(err))
    return True


def _from_source(config: Config, options: Options):
    """The stage-end checkpoint of ``--from DIR --stage NAME``, checked against the new config."""
    src = options.from_dir
    if options.from_stage is None:
        raise BadInput("--from needs --stage NAME (the stage whose end state the new run starts from)")
    try:
        folders.check_existing_run(src)
    except OutputError as err:
        raise BadInput(f"--from {err}") from None
    if src.resolve() == options.out.resolve():
        raise BadInput("--from: the new run needs its own --out folder")
    path = stage_checkpoint(src, options.from_stage)
    if path is None:
        have = stage_checkpoints(src)
        raise BadInput(f"--from {src}: no checkpoint at the end of a stage named {options.from_stage!r} "
                       f"(finished stages: {', '.join(have) or 'none'})")
    arrays, meta, text = read_checkpoint(path)
    source_config = load_text(text)
    index = int(meta["stage_index"]) - 1
    names = [s.name or s.kind for s in config.stages]
    problems = []
    if index >= len(config.stages) or names[index] != options.from_stage:
        problems.append(f"stages[{index}]: the new config must have stage {options.from_stage!r} at index {index}")
    problems += config_disagreements(source_config, config, index)
    if index + 1 >= len(config.stages):
        problems.append(f"stages: nothing after stage {options.from_stage!r} to run")
    if problems:
        raise ConfigError([f"--from {src} --stage {options.from_stage}: the config does not agree with the "
                           "specimen's run:"] + problems)
    # The servo may differ (a servo study from one consolidated state is a fair use), but the
    # stages already run used the source's: say so, key by key.
    for difference in differences("servo", as_raw(source_config).get("servo"), as_raw(config).get("servo")):
        print(f"tdem: note (--from): {difference}; the stages up to {options.from_stage!r} ran with the "
              "specimen's run's value, the rest runs with this one", file=sys.stderr)
    return arrays, meta


def _copy_history(writer, source_dir: Path, meta: dict, stage: str) -> None:
    """The source run's /series rows and snapshots up to the checkpoint, so the new file tells the whole story."""
    import h5py

    rows = int(meta["series_rows"])
    keep = set(meta["snapshots"])
    with h5py.File(source_dir / folders.RESULTS_NAME, "r", locking=False) as src:
        series = {name: data[:rows] for name, data in src["series"].items()}
        snapshots = {}
        if "snapshots" in src:
            for name in keep & set(src["snapshots"]):
                group = src["snapshots"][name]
                snapshots[name] = ({k: group[k][()] for k in group}, dict(group.attrs))
    writer.seed_series(series, rows)
    for name in sorted(snapshots, key=int):
        writer.write_snapshot(int(name), *snapshots[name])
    writer.set_attrs(from_run=str(source_dir.resolve()), from_stage=stage)

