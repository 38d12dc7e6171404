"""Command line: ``tdem run [CONFIG] --out DIR [--set key=value ...]``, ``tdem render RUN_DIR``,
``tdem report RUN_DIR``, ``tdem summarize RUN_DIR``, ``tdem export RUN_DIR``.

Exit codes (design.md output contract): 0 success, 2 bad config (the message
names the key), 1 a run that failed (the message names stage, step and cause),
130 interrupted (Ctrl-C; results so far are kept).
"""

from __future__ import annotations

import argparse
import sys
from importlib import resources
from pathlib import Path

from .config import ConfigError, effective_toml, load, load_text

EXIT_OK, EXIT_FAILED, EXIT_BAD_CONFIG, EXIT_INTERRUPTED = 0, 1, 2, 130


def default_config_text() -> str:
    """The embedded default case (configs/quick.toml)."""
    return resources.files("tdem").joinpath("default.toml").read_text()


def _viz_sinks(config, args: argparse.Namespace, out: Path, spec, recorder) -> list:
    """rerun and PNG-frame sinks; command-line flags override the config's [viz]."""
    from .sinks import VizSink

    viz = config.viz
    sinks = []
    mode = args.rerun[0] if args.rerun else viz.rerun
    url = args.rerun[1] if args.rerun and len(args.rerun) > 1 else (viz.rerun_url or None)
    color_by = args.color_by or viz.color_by
    if mode != "none":
        from .viz.rerun_log import RerunLogger

        logger = RerunLogger(out, mode=mode, url=url, port=args.rerun_port or viz.rerun_port, color_by=color_by,
                             forces=args.forces or viz.forces, specimen_radius=spec.radius,
                             specimen_height=spec.mould_height)
        print(f"tdem: rerun {logger.mode} -> {logger.path}" + (f", viewer URL {logger.url}" if logger.url else ""),
              file=sys.stderr)
        sinks.append(VizSink(logger, recorder, args.log_every or viz.log_every))
    frame_every = args.frame_every if args.frame_every is not None else viz.frame_every
    if frame_every:
        from .viz.frames import FrameWriter

        # Frames colour by a per-particle field; "stage" colouring is rerun's only.
        frame_color = color_by if color_by in ("displacement", "velocity") else "displacement"
        frames = FrameWriter(out, every=1, resolution=tuple(viz.resolution), color_by=frame_color)
        sinks.append(VizSink(frames, recorder, frame_every))
    return sinks


def _run(args: argparse.Namespace) -> int:
    try:
        config = _load_config(args)
    except ConfigError as err:
        print(f"tdem: {err}", file=sys.stderr)
        return EXIT_BAD_CONFIG

    from . import io, runtime, simulation, sinks as sink_types, specimen, stages  # Taichi loads here
    from .model import critical_timestep

    arch = runtime.init(config.simulation.arch)
    out = Path(args.out)
    stage_list = stages.build_stages(config)
    names = tuple(s.name for s in stage_list)
    writer = io.ResultsWriter(out / "results.h5", config_text=effective_toml(config), arch=arch, stage_names=names)
    sinks: list = [sink_types.ProgressSink()]
    if config.specimen is not None:
        try:
            sim, spec = specimen.build_specimen(config)
        except ValueError as err:  # e.g. more balls than the mould can hold
            print(f"tdem: invalid config:\n  specimen: {err}", file=sys.stderr)
            writer.close()
            return EXIT_BAD_CONFIG
        recorder = sink_types.Recorder()
        sinks.append(sink_types.SeriesSink(writer, recorder, config.output.snapshot_every,
                                               snapshot_at_strain=config.output.snapshot_at_strain))
        sinks += _viz_sinks(config, args, out, spec, recorder)
    else:
        sim, spec = simulation.from_config(config), None
        if config.output.trajectory:
            sinks.append(sink_types.TrajectorySink(writer))
    # sqrt(m/k) grows with the radius: judge the specimen at its final size.
    critical = critical_timestep(sim.model) / (spec.initial_scale if spec is not None else 1.0)
    if config.simulation.dt > 0.5 * critical:
        print(f"tdem: warning: simulation.dt = {config.simulation.dt:g} s is above half the critical time step "
              f"{critical:.3g} s of the smallest ball on its stiffest contact; expect an unstable run",
              file=sys.stderr)
    run = stages.Run(sim=sim, sinks=sinks, stage_names=names, config=config, specimen=spec)
    try:
        stages.run_stages(run, stage_list)
    except stages.RunFailed as err:
        print(f"tdem: run failed: {err}", file=sys.stderr)
        print(f"tdem: results up to the failure are in {out / 'results.h5'}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print(f"\ntdem: interrupted in stage {names[run.stage_index]!r} at step {sim.state.step}; "
              f"results so far are in {out / 'results.h5'}", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        for sink in sinks:
            sink.close()
        writer.close()
    print(f"tdem: done, {sim.state.step} steps; results in {out / 'results.h5'}")
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="tdem", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a config (no config: the embedded quick case)")
    run.add_argument("config", nargs="?", help="TOML config file")
    run.add_argument("--out", default="runs/latest", help="output directory (default runs/latest)")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a config value, e.g. --set contact.ball_ball.fric=0.5")
    run.add_argument("--rerun", nargs="+", metavar=("MODE", "URL"),
                     help="rerun logging: 'save' (DIR/tdem.rrd), 'serve' (gRPC on 127.0.0.1, also saves) "
                          "or 'connect URL' (falls back to saving if nothing listens)")
    run.add_argument("--rerun-port", type=int, help="port for --rerun serve (default viz.rerun_port)")
    run.add_argument("--log-every", type=int, help="steps between rerun logs (default viz.log_every)")
    run.add_argument("--frame-every", type=int, help="steps between PNG frames in DIR/frames, 0 none "
                                                      "(default viz.frame_every)")
    run.add_argument("--color-by", choices=("displacement", "velocity", "stage"),
                     help="particle colour in rerun and frames (default viz.color_by)")
    run.add_argument("--forces", choices=("all", "above_mean", "none"),
                     help="which contact forces rerun logs (default viz.forces)")
    show = sub.add_parser("config", help="print the effective config as TOML, every key resolved")
    show.add_argument("config", nargs="?", help="TOML config file (default: the embedded quick case)")
    show.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                      help="override a config value, as for tdem run")
    render = sub.add_parser("render", help="render PNG frames (and an animation) from a run's snapshots")
    render.add_argument("run_dir", help="a directory holding results.h5")
    render.add_argument("--animate", action="store_true", help="also assemble an animation per view")
    render.add_argument("--fps", type=float, default=5.0)
    render.add_argument("--resolution", default="1280x720", help="WIDTHxHEIGHT")
    _add_report_parsers(sub)
    args = parser.parse_args(argv)
    if args.command in ("report", "summarize", "export"):
        return _report(args)
    if args.command == "run":
        if args.rerun and (args.rerun[0] not in ("save", "serve", "connect")
                           or (args.rerun[0] == "connect") != (len(args.rerun) == 2) or len(args.rerun) > 2):
            print("tdem: --rerun: expected 'save', 'serve' or 'connect URL'", file=sys.stderr)
            return EXIT_BAD_CONFIG
        return _run(args)
    if args.command == "config":
        return _show_config(args)
    return _render(args)


def _load_config(args: argparse.Namespace):
    """The config of ``args.config`` (or the embedded default) with ``args.set`` applied."""
    if args.config is None:
        return load_text(default_config_text(), tuple(args.set))
    return load(args.config, tuple(args.set))


def _show_config(args: argparse.Namespace) -> int:
    try:
        config = _load_config(args)
    except ConfigError as err:
        print(f"tdem: {err}", file=sys.stderr)
        return EXIT_BAD_CONFIG
    sys.stdout.write(effective_toml(config))
    return EXIT_OK


def _render(args: argparse.Namespace) -> int:
    results = Path(args.run_dir) / "results.h5"
    if not results.exists():
        print(f"tdem: render: no results.h5 in {args.run_dir}", file=sys.stderr)
        return EXIT_BAD_CONFIG
    try:
        width, height = (int(v) for v in args.resolution.lower().split("x"))
    except ValueError:
        print(f"tdem: render --resolution: expected WIDTHxHEIGHT, got {args.resolution!r}", file=sys.stderr)
        return EXIT_BAD_CONFIG
    from . import runtime
    from .viz.frames import VIEWS, render_run

    runtime.init("cpu")
    output = render_run(args.run_dir, views=VIEWS, resolution=(width, height), animate=args.animate, fps=args.fps)
    for view, paths in output.frames.items():
        print(f"tdem: {len(paths)} {view} frames in {Path(args.run_dir) / 'frames'}")
    for view, path in output.animations.items():
        print(f"tdem: animation {path}")
    return EXIT_OK


def _add_report_parsers(sub) -> None:
    """``tdem report``, ``tdem summarize`` and ``tdem export`` (read results.h5 only; no Taichi)."""
    report = sub.add_parser("report", help="figures, summary.json and summary.md in RUN_DIR/report/ "
                                           "(or several runs overlaid with --compare OUT)")
    report.add_argument("run_dir", nargs="+", help="directories holding results.h5 (a run in progress too)")
    report.add_argument("--at", default="5,15,20,40", help="shear strains [%%] for the table, roses and profiles")
    report.add_argument("--compare", metavar="OUT", help="overlay the runs' curves in directory OUT")
    summarize = sub.add_parser("summarize", help="print a run's headline numbers (those of summary.json)")
    summarize.add_argument("run_dir", help="a directory holding results.h5")
    summarize.add_argument("--at", default="5,15,20,40", help="shear strains [%%]")
    export = sub.add_parser("export", help="ParaView (XDMF, VTK) and CSV files beside results.h5 "
                                           "(no flag: all three)")
    export.add_argument("run_dir", help="a directory holding results.h5")
    export.add_argument("--xdmf", action="store_true", help="results.xdmf pointing into results.h5 (no copy)")
    export.add_argument("--vtk", action="store_true", help="vtk/*.vtp per snapshot and snapshots.pvd")
    export.add_argument("--csv", action="store_true", help="series.csv, a header naming each column and unit")


def _report(args: argparse.Namespace) -> int:
    """report / summarize / export; bad input (exit 2) is one line naming the problem."""
    from .report import ReportError

    try:
        if args.command == "export":
            from .export import export

            for path in export(args.run_dir, xdmf=args.xdmf, vtk=args.vtk, csv=args.csv):
                print(f"tdem: wrote {path}")
            return EXIT_OK
        from . import report

        at = report.parse_at(args.at)
        if args.command == "summarize":
            sys.stdout.write(report.summary_text(report.summarize(report.read_run(args.run_dir), at)))
            return EXIT_OK
        if args.compare:
            written, notes = report.compare(args.run_dir, args.compare, at=at)
        elif len(args.run_dir) > 1:
            print("tdem: report: several runs need --compare OUT", file=sys.stderr)
            return EXIT_BAD_CONFIG
        else:
            written, notes = report.report(args.run_dir[0], at=at)
    except ReportError as err:
        print(f"tdem: {args.command}: {err}", file=sys.stderr)
        return EXIT_BAD_CONFIG
    for path in written:
        print(f"tdem: wrote {path}")
    for note in notes:
        print(f"tdem: note: {note}", file=sys.stderr)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
