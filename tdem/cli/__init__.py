"""Command line: ``tdem run [CONFIG] --out DIR [--set key=value ...]``, ``tdem config``, ``tdem render RUN_DIR``,
``tdem report RUN_DIR``, ``tdem summarize RUN_DIR``, ``tdem export RUN_DIR``, ``tdem sweep``, ``tdem calibrate``.

Exit codes (scripts can trust them):
  0    done
  1    the run failed (physics: non-finite state, balls escaped, a stage out of
       budget or stalled); the message names stage, step, cause and value
  2    bad input of any kind: config (the message names the key), decoding,
       flags, output folder, --resume / --from folders, render inputs
  3    an internal error: one line on screen, the traceback in RUN_DIR/error.log
  130  SIGINT, 143 SIGTERM, 129 SIGHUP: stopped cleanly (record, snapshot,
       checkpoint); the message gives the command that resumes the run

tdem sweep / tdem calibrate: 0 every trial done (calibrate: at least one
complete), 1 a trial failed (sweep) or none completed (calibrate), 2 bad input
(before anything is written), 130/143/129 stopped (the same command continues).
"""

from __future__ import annotations

import signal as _signal
import sys as _sys


_EARLY_SIGNALS: list[int] = []


def _note_early_signal(signum, frame):
    """A signal before main() runs: noted, and answered when main() starts (nothing written yet). Not
    raised here: raised inside a library's import it can be swallowed by the library's own
    ``except`` (the run then went on as if never stopped) or turn into another error."""
    _EARLY_SIGNALS.append(signum)


# The command (the `tdem` script, or `python -m tdem.cli`, whose argv[0] is "-m" while this package
# is imported on the way to its __main__), not a library import.
if _sys.argv[0] == "-m" or _sys.argv[0].rsplit("/", 1)[-1] == "tdem":
    for _s in (_signal.SIGINT, _signal.SIGTERM, _signal.SIGHUP):
        _signal.signal(_s, _note_early_signal)

import argparse  # noqa: E402 - after the handlers, so a Ctrl-C during imports is noted
import math  # noqa: E402
import os  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import traceback  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

from tdem.config import (FORCE_SELECTIONS, FRAME_FORCE_SELECTIONS, FRAME_VIEWS, LIVE_COLORS,  # noqa: E402
                     RENDER_COLORS, RERUN_MODES, ConfigError, default_config_text, effective_toml, load,
                     load_text)
from tdem.errors import TdemError  # noqa: E402
from tdem.lifecycle.signals import Interrupted, Interrupts  # noqa: E402
from tdem.lifecycle.folders import BadInput  # noqa: E402

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
DESCRIPTION = """\
tdem: a Taichi discrete element simulator of the NGI-type (VDDCSS) simple shear test.

`tdem run` runs a config (none: the embedded quick case) into a run folder;
`tdem report`, `summarize`, `export` and `render` read one; `tdem sweep` and
`tdem calibrate` run studies of many. `tdem COMMAND --help` for each."""
EXIT_BAD_CONFIG = EXIT_BAD_INPUT
MAX_RESOLUTION = 16384

_hung_sinks = False  # a sink's close timed out: entry() ends the process without waiting for its thread


class _Parser(argparse.ArgumentParser):
    """argparse that raises instead of exiting, so every message goes through main's one exit path."""

    def error(self, message):
        raise BadInput(f"{self.prog}: {message}")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="tdem", description=DESCRIPTION,
                     epilog="exit codes: 0 done, 1 run failed, 2 bad input, 3 internal error, "
                            "130/143/129 SIGINT/SIGTERM/SIGHUP", formatter_class=argparse.RawDescriptionHelpFormatter)
    from tdem import __version__

    parser.add_argument("--version", action="version", version=f"tdem {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run = sub.add_parser("run", help="run a config (no config: the embedded quick case)")
    run.add_argument("config", nargs="?", help="TOML config file")
    run.add_argument("--out", default="runs/latest", help="output directory (default runs/latest)")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                     help="override a config value, e.g. --set contact.ball_ball.fric=0.5")
    run.add_argument("--overwrite", action="store_true",
                     help="replace an earlier run in --out (its files only; never a folder a live run uses)")
    run.add_argument("--resume", metavar="RUN_DIR",
                     help="continue RUN_DIR from its latest checkpoint, appending to its results.h5")
    run.add_argument("--from", dest="from_dir", metavar="RUN_DIR",
                     help="start from the state at the end of --stage NAME of another run (same specimen)")
    run.add_argument("--stage", metavar="NAME", help="with --from: the stage whose end state to start from")
    run.add_argument("--force", action="store_true", help="run even with a time step above the safe fraction")
    viz = run.add_argument_group("viewing (each flag is a shorthand for --set viz.KEY=VALUE, so it is checked "
                                 "like the config and stored with it)")
    viz.add_argument("--rerun", nargs="+", metavar=("MODE", "URL"),
                     help="rerun logging: 'save' (DIR/tdem.rrd), 'serve' (gRPC on 127.0.0.1, also saves) "
                          "or 'connect URL' (falls back to saving if nothing answers)")
    viz.add_argument("--rerun-port", type=int, help="port for --rerun serve (viz.rerun_port, default 9877)")
    viz.add_argument("--serve-linger", type=float, metavar="SECONDS",
                     help="--rerun serve: keep serving this long after the run (viz.serve_linger, default 600)")
    viz.add_argument("--log-every", type=int, help="steps between rerun logs of the 3-D scene (viz.log_every)")
    viz.add_argument("--frame-every", type=int, help="steps between PNG frames in DIR/frames, 0 none "
                                                      "(viz.frame_every)")
    viz.add_argument("--color-by", choices=LIVE_COLORS,
                     help="particle colour in rerun and frames (viz.color_by)")
    viz.add_argument("--color-range", metavar="LO,HI",
                     help="fixed colour-bar range of frames in m (m/s for velocity) (viz.color_range)")
    viz.add_argument("--forces", choices=FORCE_SELECTIONS,
                     help="which contact forces rerun logs (viz.forces)")
    viz.add_argument("--force-range", metavar="LO,HI",
                     help="fixed normal-force range of force frames and rerun's network in N (viz.force_range; "
                          "default 0 to 4 sigma d^2)")
    show = sub.add_parser("config", help="print the effective config as TOML, every key resolved")
    show.add_argument("config", nargs="?", help="TOML config file (default: the embedded quick case)")
    show.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                      help="override a config value, as for tdem run")
    show.add_argument("--reference", action="store_true",
                      help="print the reference of every key (unit, default, allowed values) as Markdown")
    render = sub.add_parser("render", help="render PNG frames (and an animation) from a run's snapshots")
    render.add_argument("run_dir", help="a directory holding results.h5")
    render.add_argument("--view", action="append", choices=FRAME_VIEWS + ("all",),
                        help="view to render (repeat for several; default all three)")
    render.add_argument("--color-by", default="displacement", choices=RENDER_COLORS,
                        help="particle colour of the cut-away view (default displacement)")
    render.add_argument("--color-range", metavar="LO,HI",
                        help="colour-bar range in m (m/s, m for radius); default: the range over all snapshots")
    render.add_argument("--force-range", metavar="LO,HI",
                        help="normal-force range of the force views in N (default: the run's viz.force_range or "
                             "0 to 4 sigma d^2, as its live frames)")
    render.add_argument("--forces", default="above_mean", choices=FRAME_FORCE_SELECTIONS,
                        help="contacts the force view draws (default above_mean: the strong chains)")
    render.add_argument("--animate", action="store_true", help="also assemble an animation per view "
                                                               "(MP4 with imageio-ffmpeg, GIF otherwise)")
    render.add_argument("--fps", type=float, default=5.0)
    render.add_argument("--resolution", default="1280x720", help="WIDTHxHEIGHT")
    _add_report_parsers(sub)
    _add_study_parsers(sub)
    return parser


class _LogAction(argparse.Action):
    """``--log`` after a ``--vary KEY=LO:HI``: that range is sampled on a log scale."""

    def __call__(self, parser, namespace, values, option_string=None):
        vary = getattr(namespace, "vary", None) or []
        if not vary:
            raise BadInput("--log goes after the --vary KEY=LO:HI it applies to")
        namespace.log_flags = list(getattr(namespace, "log_flags", None) or []) + [len(vary) - 1]


def _add_study_parsers(sub) -> None:
    """``tdem sweep`` and ``tdem calibrate``: trials as ``tdem run`` subprocesses on Dask workers (tdem.studies.sweep)."""
    def common(p, vary_help: str) -> None:
        p.add_argument("config", nargs="?", help="TOML config file (default: the embedded quick case)")
        p.add_argument("--vary", action="append", default=[], metavar="KEY=VALUES", help=vary_help)
        p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override a config value in every trial, as for tdem run")
        p.add_argument("--out", required=True, help="the study's folder (a run folder per trial inside it)")
        where = p.add_mutually_exclusive_group()
        where.add_argument("--workers", type=int, metavar="N",
                           help="trials at a time on a local Dask cluster (default: one per two cores); "
                                "each gets the cores shared out (at least 1 thread), more threads than cores "
                                "only with --threads-per-trial")
        where.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                           help="send the trials to this running Dask scheduler instead")
        p.add_argument("--threads-per-trial", type=int, metavar="N",
                       help="CPU threads each trial's run may use (TI_CPU_MAX_NUM_THREADS; default: the cores "
                            "divided among --workers N, else 2); given, it may ask for more threads than cores")
        p.add_argument("--force", action="store_true", help="pass --force to every trial's tdem run")

    sweep = sub.add_parser("sweep", help="run a grid of --set overrides, a run folder per trial, DIR/sweep.csv")
    common(sweep, "a key and its values, e.g. --vary stages.0.fric_prep=0,0.2,0.4 (repeat: the grid of all)")
    sweep.add_argument("--zip", action="store_true", help="pair the i-th values of every --vary instead of the grid")
    sweep.add_argument("--retry-failed", action="store_true", help="run failed trials again (default: keep them)")
    cal = sub.add_parser("calibrate", help="fit config values to a lab curve (Optuna TPE), DIR/trials.csv, "
                                           "DIR/best.toml")
    common(cal, "a key and its range, e.g. --vary contact.ball_ball.fric=0.3:0.8 (repeat for several)")
    cal.add_argument("--log", action=_LogAction, nargs=0, dest="log_flags", default=[],
                     help="sample the --vary just before it on a log scale")
    cal.add_argument("--lab", required=True, metavar="LAB.csv",
                     help="the lab curve: columns shear_strain, stress_ratio, volumetric_strain (fractions)")
    cal.add_argument("--trials", type=int, required=True, metavar="N", help="trials in the study (in all)")
    cal.add_argument("--weight", action="append", default=[], metavar="CURVE=W",
                     help="weight of stress_ratio or volumetric_strain in the objective (default 1 each)")
    cal.add_argument("--seed", type=int, default=0, help="seed of the TPE sampler (default 0)")
    cal.add_argument("--startup-trials", type=int, metavar="N",
                     help="random trials before TPE models the results (default trials / 3, 1 to 10)")
    cal.add_argument("--batch", type=int, metavar="N",
                     help="trials asked at a time, each batch finished before the next (default: the workers)")
    cal.add_argument("--best", type=int, default=3, metavar="N", help="trials in the compare figure (default 3)")


def main(argv: list[str] | None = None) -> int:
    """The ``tdem`` command; returns its exit code and never lets a traceback reach the screen."""
    interrupts = Interrupts().install()
    if _EARLY_SIGNALS:
        name = _signal.Signals(_EARLY_SIGNALS[0]).name
        print(f"\ntdem: {name} received during start-up; nothing was written", file=sys.stderr)
        interrupts.restore()
        return 128 + _EARLY_SIGNALS[0]
    context: dict = {"lock": None, "dir": None}
    # Only the text warnings print to stderr is changed: a caller that records warnings
    # (pytest.warns, catch_warnings(record=True)) still gets the warning objects.
    formatted = warnings.formatwarning
    warnings.formatwarning = _one_line_warning
    try:
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as done:  # --help, --version
            return int(done.code or 0) if not isinstance(done.code, str) else EXIT_BAD_INPUT
        if args.command == "run":
            return _run(args, interrupts, context)
        if args.command == "config":
            return _show_config(args)
        if args.command in ("report", "summarize", "export"):
            return _report(args)
        if args.command == "sweep":
            from tdem.studies.sweep import sweep_main

            return sweep_main(args, default_config_text())
        if args.command == "calibrate":
            from tdem.studies.calibrate import calibrate_main

            return calibrate_main(args, default_config_text())
        context["dir"] = args.run_dir
        return _render(args)
    except Interrupted as stop:
        print(f"\ntdem: {stop} received during start-up; nothing was written", file=sys.stderr)
        return stop.code
    except KeyboardInterrupt:
        print("\ntdem: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except TdemError as err:  # the one family: each kind carries its exit code
        print(f"tdem: {err}", file=sys.stderr)
        return err.exit_code
    except Exception as err:  # noqa: BLE001 - the one place internal errors are reported
        return _internal_error(err, context)
    finally:
        lock = context.get("lock")
        if lock is not None:
            lock.release()
        interrupts.restore()
        warnings.formatwarning = formatted


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    """A warning on the command line: ``tdem: warning: TEXT``, one line, no Python source line."""
    return "tdem: warning: " + " ".join(str(message).split()) + "\n"


def _internal_error(err: BaseException, context: dict) -> int:
    """One line on screen; the traceback in RUN_DIR/error.log (a temporary file when no folder is ours)."""
    text = "".join(traceback.format_exception(type(err), err, err.__traceback__))
    lock = context.get("lock")
    folder = Path(lock.path.parent) if lock is not None else (Path(context["dir"]) if context.get("dir") else None)
    path = None
    if folder is not None:
        try:
            path = folder / "error.log"
            with open(path, "a") as f:
                f.write(text)
        except OSError:
            path = None
    if path is None:
        try:
            fd, name = tempfile.mkstemp(prefix="tdem-error-", suffix=".log")
            with os.fdopen(fd, "w") as f:
                f.write(text)
            path = Path(name)
        except OSError:
            path = None
    where = f"traceback in {path}" if path else "no traceback file could be written"
    message = str(err).splitlines()[0] if str(err) else ""
    print(f"tdem: internal error: {type(err).__name__}: {message} ({where})", file=sys.stderr)
    return EXIT_INTERNAL


def _add_report_parsers(sub) -> None:
    """``tdem report``, ``tdem summarize`` and ``tdem export`` (read results.h5 only; no Taichi)."""
    report = sub.add_parser("report", help="figures, summary.json and summary.md in RUN_DIR/report/ "
                                           "(or several runs overlaid with --compare OUT)")
    report.add_argument("run_dir", nargs="+", help="directories holding results.h5 (a run in progress too)")
    report.add_argument("--at", default="5,15,20,40", help="shear strains [%%] for the table, roses and profiles")
    report.add_argument("--compare", metavar="OUT", help="overlay the runs' curves in directory OUT")
    report.add_argument("--lab", metavar="LAB.csv", help="with --compare: draw this lab curve under the runs' "
                                                         "(the CSV tdem calibrate --lab reads)")
    summarize = sub.add_parser("summarize", help="print a run's headline numbers (those of summary.json)")
    summarize.add_argument("run_dir", help="a directory holding results.h5")
    summarize.add_argument("--at", default="5,15,20,40", help="shear strains [%%]")
    export = sub.add_parser("export", help="ParaView (XDMF, VTK) and CSV files beside results.h5 "
                                           "(no flag: all three)")
    export.add_argument("run_dir", help="a directory holding results.h5")
    export.add_argument("--xdmf", action="store_true", help="results.xdmf pointing into results.h5 (no copy; the "
                                                            "balls' vertex cells in results_cells.h5)")
    export.add_argument("--vtk", action="store_true", help="a VTK PolyData file (.vtp) per snapshot in vtk/, and snapshots.pvd")
    export.add_argument("--csv", action="store_true", help="series.csv, a header naming each column and unit")
    export.add_argument("--curve", action="store_true", help="shear_curve.csv: the shear stage's shear_strain, "
                                                             "stress_ratio, volumetric_strain (a --lab file; only "
                                                             "when asked)")


def _report(args: argparse.Namespace) -> int:
    """report / summarize / export; bad input (exit 2) is one line naming the problem."""
    from tdem.studies.calibrate import LabError
    from tdem.results.summary import ReportError

    try:
        if args.command == "export":
            from tdem.results.export import export

            if args.curve:
                from tdem.studies.calibrate import write_lab_curve

                try:
                    print(f"tdem: wrote {write_lab_curve(args.run_dir)}")
                except ValueError as err:
                    raise ReportError(f"{args.run_dir}: {err}") from None
                if not (args.xdmf or args.vtk or args.csv):
                    return EXIT_OK
            for path in export(args.run_dir, xdmf=args.xdmf, vtk=args.vtk, csv=args.csv):
                print(f"tdem: wrote {path}")
            return EXIT_OK
        from tdem.results import report
        from tdem.results.summary import parse_at, read_run, summarize, summary_text

        at = parse_at(args.at)
        if args.command == "summarize":
            sys.stdout.write(summary_text(summarize(read_run(args.run_dir), at)))
            return EXIT_OK
        if args.lab and not args.compare:
            raise ReportError("--lab goes with --compare OUT")
        if args.compare:
            reference = None
            if args.lab:
                from tdem.studies.calibrate import read_lab

                reference = (f"lab curve {Path(args.lab).name}", read_lab(args.lab))
            written, notes = report.compare(args.run_dir, args.compare, at=at, reference=reference)
        elif len(args.run_dir) > 1:
            print("tdem: report: several runs need --compare OUT", file=sys.stderr)
            return EXIT_BAD_CONFIG
        else:
            written, notes = report.report(args.run_dir[0], at=at)
    except (ReportError, LabError) as err:
        print(f"tdem: {args.command}: {err}", file=sys.stderr)
        return EXIT_BAD_CONFIG
    for path in written:
        print(f"tdem: wrote {path}")
    for note in notes:
        print(f"tdem: note: {note}", file=sys.stderr)
    return EXIT_OK


def entry() -> None:
    """Console script: main(), then exit without waiting for a sink thread that never finished closing."""
    code = main()
    if _hung_sinks:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


# Each viz flag of `tdem run` is a shorthand for `--set viz.<key>=...`: checked by the config.
VIZ_FLAGS = {"rerun_port": "--rerun-port", "serve_linger": "--serve-linger", "log_every": "--log-every",
             "frame_every": "--frame-every", "color_by": "--color-by", "color_range": "--color-range",
             "forces": "--forces", "force_range": "--force-range", "rerun": "--rerun", "rerun_url": "--rerun"}


def parse_range(flag: str, text: str) -> list[float]:
    """``LO,HI`` -> [lo, hi] (BadInput naming the flag otherwise)."""
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise BadInput(f"{flag}: expected LO,HI (two numbers), got {text!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo < hi):
        raise BadInput(f"{flag}: must be LO,HI with 0 <= LO < HI, got {text!r}")
    return [lo, hi]


def viz_overrides(args: argparse.Namespace) -> tuple[str, ...]:
    """The viz flags given, as ``viz.<key>=<TOML value>`` overrides (applied after --set, so they win)."""
    from tdem.config import toml_value

    values: dict = {}
    if args.rerun:
        if (args.rerun[0] not in RERUN_MODES[1:]
                or (args.rerun[0] == "connect") != (len(args.rerun) == 2) or len(args.rerun) > 2):
            raise BadInput("--rerun: expected 'save', 'serve' or 'connect URL'")
        values["rerun"] = args.rerun[0]
        if len(args.rerun) == 2:
            values["rerun_url"] = args.rerun[1]
    for key in ("rerun_port", "serve_linger", "log_every", "frame_every", "color_by", "forces"):
        value = getattr(args, key, None)
        if value is not None:
            values[key] = value
    if getattr(args, "color_range", None) is not None:
        values["color_range"] = parse_range("--color-range", args.color_range)
    if getattr(args, "force_range", None) is not None:
        values["force_range"] = parse_range("--force-range", args.force_range)
    return tuple(f"viz.{key}={toml_value(value)}" for key, value in values.items())


def _name_flags(err: ConfigError) -> ConfigError:
    """A problem with a key that a flag set names the flag too: ``--rerun-port (viz.rerun_port): ...``."""
    problems = []
    for text in err.problems:
        key, _, rest = text.partition(":")
        name = key[4:].split("[", 1)[0] if key.startswith("viz.") else None
        problems.append(f"{VIZ_FLAGS[name]} ({key}):{rest}" if name in VIZ_FLAGS else text)
    return ConfigError(problems)


def _check_run_flags(args: argparse.Namespace) -> None:
    if args.resume and (args.config or args.set or args.from_dir or args.overwrite):
        raise BadInput("--resume RUN_DIR continues that run with its own config: give no CONFIG, --set, "
                       "--from or --overwrite with it")
    if args.stage and not args.from_dir:
        raise BadInput("--stage goes with --from RUN_DIR")
    if args.from_dir and not args.stage:
        raise BadInput("--from RUN_DIR needs --stage NAME (the stage whose end state to start from)")
    for name in ("out", "resume", "from_dir", "config"):
        value = getattr(args, name)
        flag = {"from_dir": "--from", "config": "CONFIG"}.get(name, f"--{name}")
        if value is not None and "\x00" in value:
            raise BadInput(f"{flag}: the path contains a NUL byte")
        if value is not None and not value.strip():
            raise BadInput(f"{flag}: an empty path is not a folder" if name != "config" else
                           "CONFIG: an empty path is not a file")


def _run(args: argparse.Namespace, interrupts: Interrupts, context: dict) -> int:
    global _hung_sinks
    from tdem.lifecycle.runner import Options, execute

    _check_run_flags(args)
    overrides = viz_overrides(args)
    try:
        config = None if args.resume else _load_config(args, overrides)
        if args.resume and overrides:  # checked now, applied to the run's own config once it is read
            load_text(default_config_text(), overrides)
    except ConfigError as err:
        raise _name_flags(err) from None
    out = Path(args.resume or args.out)
    options = Options(out=out, overwrite=args.overwrite, force=args.force, resume=bool(args.resume),
                      from_dir=Path(args.from_dir) if args.from_dir else None, from_stage=args.stage,
                      viz_overrides=overrides)
    outcome = execute(config, options, interrupts, context)
    _hung_sinks = _hung_sinks or outcome.hung_sinks
    if outcome.failure is not None:
        err = outcome.failure
        print(f"tdem: run failed: {err}", file=sys.stderr)
        kept = " and a snapshot of the failed state" if err.snapshot_kept else ""
        print(f"tdem: results up to the failure{kept} are in {err.results}", file=sys.stderr)
    return outcome.code


def _load_config(args: argparse.Namespace, extra: tuple[str, ...] = ()):
    """The config of ``args.config`` (or the embedded default) with ``args.set`` (then ``extra``) applied."""
    if args.config is None:
        return load_text(default_config_text(), tuple(args.set) + extra)
    return load(args.config, tuple(args.set) + extra)


def _show_config(args: argparse.Namespace) -> int:
    if args.reference:
        from tdem.config.reference import reference_markdown

        sys.stdout.write(reference_markdown())
        return EXIT_OK
    config = _load_config(args)
    sys.stdout.write(effective_toml(config))
    return EXIT_OK


def _check_render_input(results: Path) -> None:
    """Every snapshot of results.h5 must read as a frame (BadInput naming the problem otherwise)."""
    import h5py

    from tdem.viz.frames import frame_from_snapshot, snapshot_steps

    if not results.is_file():
        raise BadInput(f"render: no results.h5 in {results.parent}")
    try:
        h5 = h5py.File(results, "r", locking=False)
    except OSError as err:
        size = results.stat().st_size
        state = "empty" if size == 0 else "not a readable HDF5 file (truncated or corrupt?)"
        raise BadInput(f"render: {results} is {state}: {err}") from None
    with h5:
        try:
            steps = snapshot_steps(h5)
        except (ValueError, TypeError, OSError, KeyError) as err:
            raise BadInput(f"render: {results}: /snapshots cannot be read ({err})") from None
        if not steps:
            raise BadInput(f"render: {results} has no /snapshots to render")
        for step in steps:
            try:
                frame = frame_from_snapshot(h5, step)
            except (KeyError, ValueError, TypeError, IndexError, OSError, AttributeError) as err:
                raise BadInput(f"render: {results}: snapshot {step} is damaged or incomplete "
                               f"({type(err).__name__}: {err})") from None
            if frame.particle_count == 0:
                raise BadInput(f"render: {results}: snapshot {step} has no balls")


def _render(args: argparse.Namespace) -> int:
    from tdem.lifecycle.folders import check_writable

    if not (math.isfinite(args.fps) and args.fps > 0):
        raise BadInput(f"render --fps: must be a positive number, got {args.fps}")
    if args.color_range:
        parse_range("render --color-range", args.color_range)
    if args.force_range:
        parse_range("render --force-range", args.force_range)
    try:
        width, height = (int(v) for v in args.resolution.lower().split("x"))
    except ValueError:
        raise BadInput(f"render --resolution: expected WIDTHxHEIGHT, got {args.resolution!r}") from None
    if not (16 <= width <= MAX_RESOLUTION and 16 <= height <= MAX_RESOLUTION):
        raise BadInput(f"render --resolution: each side must be 16 to {MAX_RESOLUTION} px, got {width}x{height}")
    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise BadInput(f"render: {run_dir} is not a folder")
    _check_render_input(run_dir / "results.h5")
    check_writable(run_dir / "frames")
    from tdem.solver import runtime
    from tdem.viz.frames import render_run

    views = FRAME_VIEWS if not args.view or "all" in args.view else tuple(dict.fromkeys(args.view))
    color_range = tuple(parse_range("render --color-range", args.color_range)) if args.color_range else None
    force_range = tuple(parse_range("render --force-range", args.force_range)) if args.force_range else None
    runtime.init("cpu")
    output = render_run(args.run_dir, views=views, resolution=(width, height), animate=args.animate, fps=args.fps,
                        color_by=args.color_by, color_range=color_range, forces=args.forces,
                        force_range=force_range)
    for view, paths in output.frames.items():
        print(f"tdem: {len(paths)} {view} frames in {Path(args.run_dir) / 'frames'}")
    for view, path in output.animations.items():
        print(f"tdem: animation {path}")
    if output.animations and not any(p.suffix == ".mp4" for p in output.animations.values()):
        print("tdem: GIF, as imageio-ffmpeg is not installed; for MP4: pip install 'tdem[video]' "
              "(or pip install imageio-ffmpeg)")
    return EXIT_OK
