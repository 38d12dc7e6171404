"""The stage manager: runs the config's [[stages]] in order.

A stage sets the control when it starts and between step chunks, says when
it is done, and has a step budget; running out of budget is a failure
(RunFailed naming the stage, step and cause), never a silent pass.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from .simulation import Simulation


class RunFailed(Exception):
    """A run went wrong; the message names stage, step and cause."""

    def __init__(self, stage: str, step: int, cause: str):
        self.stage, self.step, self.cause = stage, step, cause
        super().__init__(f"stage {stage!r} failed at step {step}: {cause}")


class Sink(Protocol):
    """Consumes records; never reaches into solver fields."""

    def record(self, run: "Run", stage_index: int) -> None: ...

    def close(self) -> None: ...


@dataclass
class Run:
    """What stages and sinks share: the simulation and where output goes."""

    sim: Simulation
    sinks: list
    stage_names: tuple[str, ...]


class CycleStage:
    """Plain time stepping for a fixed number of steps."""

    def __init__(self, config):
        self.name = config.name or config.kind
        self.steps = config.steps
        self.record_every = config.record_every
        self.budget = config.steps
        self._start = 0

    def setup(self, run: Run) -> None:
        self._start = run.sim.state.step

    def steps_until_update(self, run: Run) -> int:
        return self.steps - (run.sim.state.step - self._start)

    def update(self, run: Run) -> None:
        pass

    def done(self, run: Run) -> bool:
        return run.sim.state.step - self._start >= self.steps


def check_state(sim: Simulation) -> str | None:
    """A cause of failure if any ball has a non-finite position or velocity."""
    b = sim.model.ball_count
    position = sim.state.position.to_numpy()[:b]
    velocity = sim.state.velocity.to_numpy()[:b]
    if not (np.isfinite(position).all() and np.isfinite(velocity).all()):
        bad = int(np.flatnonzero(~np.isfinite(position).all(1) | ~np.isfinite(velocity).all(1))[0])
        return f"ball {bad} has a non-finite position or velocity (time step too large or overlaps too deep?)"
    return None


def run_stages(run: Run, stages: list) -> None:
    """Run each stage to completion, recording every stage.record_every steps."""
    sim = run.sim
    for index, stage in enumerate(stages):
        stage.setup(run)
        start = sim.state.step
        if index == 0:
            _record(run, index)
        while not stage.done(run):
            taken = sim.state.step - start
            if taken >= stage.budget:
                raise RunFailed(stage.name, sim.state.step,
                                f"stop condition not reached within its budget of {stage.budget} steps")
            to_record = stage.record_every - taken % stage.record_every
            chunk = max(1, min(to_record, stage.steps_until_update(run), stage.budget - taken))
            try:
                sim.step(chunk)
            except FloatingPointError as err:
                raise RunFailed(stage.name, sim.state.step, str(err)) from None
            stage.update(run)
            if (sim.state.step - start) % stage.record_every == 0 or stage.done(run):
                cause = check_state(sim)
                if cause:
                    raise RunFailed(stage.name, sim.state.step, cause)
                _record(run, index)


def _record(run: Run, stage_index: int) -> None:
    for sink in run.sinks:
        sink.record(run, stage_index)


STAGES = {"cycle": CycleStage}


def build_stages(config) -> list:
    return [STAGES[s.kind](s) for s in config.stages]
