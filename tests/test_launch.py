"""The step kernel is launched by name: the model, state and control each name their own arguments."""

import pytest

import scenes
from tdem.solver.launch import check_arguments


def test_bundles_name_every_step_argument_once():
    _, sim = scenes.build(scenes.two_ball_toml(1.0e-3, 1.0e-3, 1.0e-5, 0.1))
    kernel = sim._kernel()
    parts = [sim.model.step_arguments(), sim.state.step_arguments(), sim.control.step_arguments()]
    names = [name for part in parts for name in part]
    assert len(names) == len(set(names)), "a name given by two bundles"
    check_arguments(kernel, sim.step_arguments())  # all of them, nothing else
    arguments = sim.step_arguments()
    arguments.pop("dt")
    arguments["timestep"] = 1.0e-6
    with pytest.raises(TypeError, match=r"missing \['dt'\], unknown \['timestep'\]"):
        check_arguments(kernel, arguments)
