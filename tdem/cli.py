"""Command line: ``tdem run [CONFIG] --out DIR [--set key=value ...]``.

Exit codes (design.md output contract): 0 success, 2 bad config (the message
names the key), 1 a run that failed (the message names stage, step and cause).
"""

from __future__ import annotations

import argparse
import sys
from importlib import resources
from pathlib import Path

from .config import ConfigError, load, load_text

EXIT_OK, EXIT_FAILED, EXIT_BAD_CONFIG = 0, 1, 2


def default_config_text() -> str:
    """The embedded default case (configs/quick.toml)."""
    return resources.files("tdem").joinpath("default.toml").read_text()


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


def _run(args: argparse.Namespace) -> int:
    try:
        if args.config is None:
            config = load_text(default_config_text(), tuple(args.set))
        else:
            config = load(args.config, tuple(args.set))
    except ConfigError as err:
        print(f"tdem: {err}", file=sys.stderr)
        return EXIT_BAD_CONFIG

    from . import io, runtime, simulation, stages  # Taichi loads only for a valid config

    arch = runtime.init(config.simulation.arch)
    out = Path(args.out)
    sim = simulation.from_config(config)
    stage_list = stages.build_stages(config)
    names = tuple(s.name for s in stage_list)
    writer = io.ResultsWriter(out / "results.h5", config_text=config.source_text, arch=arch, stage_names=names)
    sinks = [TrajectorySink(writer)] if config.balls and config.output.trajectory else []
    run = stages.Run(sim=sim, sinks=sinks, stage_names=names)
    try:
        stages.run_stages(run, stage_list)
    except stages.RunFailed as err:
        print(f"tdem: run failed: {err}", file=sys.stderr)
        print(f"tdem: results up to the failure are in {out / 'results.h5'}", file=sys.stderr)
        return EXIT_FAILED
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
    args = parser.parse_args(argv)
    if args.command == "run":
        return _run(args)
    return EXIT_BAD_CONFIG


if __name__ == "__main__":
    sys.exit(main())
