"""The benchmark's bed: a dense packing of balls in a box of six walls, made by radius expansion.

N balls with radii uniform in [0.9, 1.6] mm, the paper's Table 1 ball-ball law,
local damping 0.7, gravity and dt = 1e-6 s, placed on a lattice in a box sized
for porosity ~0.40, grown in EXPANSION_INCREMENTS increments and settled under
gravity. tools/bench.py, tools/scaling.py and tools/wait_policy.py time steps
on it; it is a scene of listed balls, not the apparatus. Taichi must be
initialised before ``build_bed``.
"""

from __future__ import annotations

import time
import tomllib

import numpy as np


def build_config_text(box: float, height: float, reorder: bool = True, wait_policy: str | None = None) -> str:
    facets = []
    for name, point, normal in (("x_low", (-box / 2, 0, 0), (1, 0, 0)), ("x_high", (box / 2, 0, 0), (-1, 0, 0)),
                                ("y_low", (0, -box / 2, 0), (0, 1, 0)), ("y_high", (0, box / 2, 0), (0, -1, 0)),
                                ("floor", (0, 0, 0), (0, 0, 1)), ("lid", (0, 0, height), (0, 0, -1))):
        facets.append(f'[[facets]]\nname = "{name}"\npoint = {list(map(float, point))}\n'
                      f'normal = {list(map(float, normal))}\n')
    return f"""
[simulation]
dt = 1.0e-6
gravity = [0.0, 0.0, -9.81]
{"" if wait_policy is None else f'wait_policy = "{wait_policy}"'}
[damping]
local = 0.7
[contact.ball_ball]
emod = 1.5e7
fric = 0.6
rr_fric = 0.2
[contact.ball_facet]
emod = 4.0e7
fric = 0.9
rr_fric = 0.2
[neighbors]
skin = 2.0e-4
reorder = {"true" if reorder else "false"}
[[stages]]
kind = "cycle"
steps = 1
""" + "\n".join(facets)


EXPANSION_INCREMENTS = 6  # radius expansion of the lattice in this many increments ...
EXPANSION_STEPS = 300  # ... each followed by this many steps


def build_bed(n: int, seed: int, settle: int, shuffle: bool = False, reorder: bool = True,
              wait_policy: str | None = None):
    """The bench's bed: n balls on a lattice in a box of six facets, expanded to porosity ~0.40 and
    settled under gravity for ``settle`` steps; with ``shuffle`` the balls are given in a random
    order (a packing listed in any order: tdem.solver.reorder moves them into cell order at a rebuild once
    the bed is dense enough to judge, unless ``reorder`` is False: neighbors.reorder); ``wait_policy``
    is simulation.wait_policy (None: its default). Returns
    (simulation, box side [m], compile seconds, preparation seconds). Taichi must be initialised."""
    from tdem import config
    from tdem.apparatus import placement
    from tdem.solver.model import build_model
    from tdem.solver.simulation import make_simulation

    rng = np.random.default_rng(seed)
    radius = rng.uniform(0.9e-3, 1.6e-3, n)
    porosity = 0.40
    box = (placement.solid_volume(radius) / (1 - porosity)) ** (1 / 3)
    domain = placement.Box((-box / 2, -box / 2, 0.0), (box / 2, box / 2, box))
    # Balls are placed here, not listed: build the sections without the whole-run checks.
    problems: list[str] = []
    cfg = config.build(config.Config, tomllib.loads(build_config_text(box, box, reorder, wait_policy)), "", problems)
    assert not problems, problems
    scale = placement.initial_scale(radius, domain)
    position = placement.place_on_lattice(radius, domain, scale, rng)
    if shuffle:
        position = position[rng.permutation(n)]
    model = build_model(cfg, radius * scale, np.full(n, 2650.0))
    sim = make_simulation(model, position, np.zeros_like(position), np.zeros_like(position),
                          np.array([f.point for f in cfg.facets]), np.zeros((6, 3)), gravity=tuple(model.gravity))

    t0 = time.perf_counter()
    sim.step(1)
    compile_s = time.perf_counter() - t0
    # Radius expansion in a few increments with calm, then settle under gravity.
    t0 = time.perf_counter()
    for _ in range(EXPANSION_INCREMENTS):
        sim.scale_ball_radii((1.0 / scale) ** (1.0 / EXPANSION_INCREMENTS))
        sim.step(EXPANSION_STEPS)
    sim.step(settle)
    prep_s = time.perf_counter() - t0
    return sim, box, compile_s, prep_s
