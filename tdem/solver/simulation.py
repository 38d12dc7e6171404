"""The time stepper: neighbours (when the skin is used up), then the step kernels (tdem.solver.step).

The step kernel (warp.sim's shape: a static Model, a State that changes, a
Control the stages write) runs, in order: every ball's listed contacts and
its contacts with each boundary; the gather and integration of the balls;
each boundary's reduction and motion. Its arrays are packed (tdem.solver.storage), so
one launch passes about twenty ndarrays where the three kernels it replaces
passed about fifty. There is no host round-trip in a step: the rebuild
check reads the device's displacement
record only every few steps, as many as the fastest particle allows (it may
use at most a quarter of the remaining half-skin a step at twice its last
speed), never more than MAX_CHECK_INTERVAL. Those steps are one launch of the
team kernel (wait_policy "spin" on the CPU), or one compute graph of step kernels.
"""


import functools
import math

import numpy as np
import taichi as ti

from tdem.solver import boundaries, integrate, neighbors, periodic, reorder, step as stepping
from tdem.solver.launch import check_arguments, launcher, read, read_vector
from tdem.config import Config
from tdem.solver.model import Model, build_model
from tdem.solver.state import Control, State

MAX_CHECK_INTERVAL = 20


class StepGraphs:
    """The step kernel as compute graphs of 1, 2, 4, ... up to MAX_CHECK_INTERVAL launches
    (tdem.solver.launch: a direct launch spends 10-20 us of Python on each of its ~35 arguments).
    ``run(arguments, n)`` advances n steps as a sum of powers of two, one graph run each, ``arguments``
    the kernel's by name."""

    def __init__(self, kernel):
        self.graphs = {}
        size = 1
        while size <= MAX_CHECK_INTERVAL:
            self.graphs[size] = launcher(kernel, size)
            size *= 2

    def run(self, arguments: dict, steps: int) -> None:
        size = max(self.graphs)
        while steps > 0:
            while size > steps:
                size //= 2
            self.graphs[size].run(arguments)
            steps -= size


@functools.cache
def step_graphs(law_key: str, ring_kind: int, periodic_cell: bool = False) -> StepGraphs:
    """The StepGraphs of step_kernel(law_key, ring_kind, periodic_cell), built once per process."""
    return StepGraphs(stepping.step_kernel(law_key, ring_kind, periodic_cell))


class Simulation:
    """Advances a State under a Model and a Control."""

    def __init__(self, model: Model, state: State, control: Control):
        self.model = model
        self.state = state
        self.control = control
        search = periodic.PeriodicSearch if model.periodic else neighbors.NeighborSearch
        self.search = search(model.particle_count, float(state.radii().max()), model.skin)
        self._cell_stress = periodic.CellStress(model.ball_count) if model.periodic else None
        self.reorderer = reorder.Reorderer()
        self._servo_out = ti.ndarray(ti.f64, shape=3)
        # How far the planes have travelled along their normals since the last rebuild [m]; inf once
        # every ball checks every plane again (boundaries.Planes.near: EVERY_PLANE until the next rebuild).
        self._plane_travel = math.inf
        self._model_arguments = model.step_arguments()  # static: built once
        check_arguments(self._kernel(), self.step_arguments())
        self.team = 0
        self._team_sync = None
        self.set_wait_policy(model.wait_policy)

    def set_wait_policy(self, policy: str) -> None:
        """How the step's workers wait (simulation.wait_policy): with "spin" on the CPU of x86-64 Linux a
        team of ``team`` workers runs each run of steps in one launch (tdem.solver.step); otherwise
        ``team`` is 0 and each phase is a parallel loop. The results are the same bit for bit."""
        self.team = stepping.team_size() if policy == "spin" and stepping.team_ready() else 0
        if self.team and self._team_sync is None:
            self._team_sync = ti.ndarray(ti.i32, shape=stepping.SYNC_WORDS)

    @property
    def time(self) -> float:
        """Simulated time [s]."""
        return self.state.step * self.model.dt

    def rebuild(self) -> None:
        """Rebuild the neighbour list now, carrying contact history across; first move the balls into
        cell order if their order has decayed (tdem.solver.reorder; not with neighbors.reorder = false)."""
        s, m = self.state, self.model
        if m.periodic:  # balls wrapped into the cell first (tdem.solver.periodic)
            periodic.wrap_balls(s.px, s.cell.unwrap, s.cell.cell, m.ball_count)
        layout = self.search.layout(s.px)  # moving the balls leaves it as it is
        if m.reorder and self.reorderer.decayed(s.px, s.slots, m.ball_count, layout):
            self.reorderer.apply(s, layout)
        if m.periodic:
            s.slots, s.reverse = self.search.rebuild_cell(s.px, s.ps, s.cell.cell, s.cell.edges(), s.slots,
                                                          s.reverse)
        else:
            s.slots, s.reverse = self.search.rebuild(s.px, s.ps, m.ball_count, s.slots, s.reverse, layout)
        integrate.copy_positions(s.px, m.particle_count)
        planes = s.planes
        boundaries.mark_near_planes(s.px, s.ps, planes.fg, planes.fa, planes.near, m.ball_count, m.facet_count,
                                    m.skin)
        self._plane_travel = 0.0
        s.needs_rebuild = False

    def reorder(self, permutation: np.ndarray | None = None) -> bool:
        """Move the balls into cell order now (or into ``permutation``, device index d then holding the
        ball now at permutation[d]) and rebuild the list; False when they already were. Results are
        the same physics, not the same bits: the sums run in another order."""
        layout = self.search.layout(self.state.px) if permutation is None else None  # only cell order needs it
        moved = self.reorderer.apply(self.state, layout, permutation)
        if moved:
            self.rebuild()
        return moved

    def check_every_plane(self) -> None:
        """Every ball checks every plane until the next rebuild: call it after moving a plane from the host."""
        self.state.planes.near.fill(boundaries.EVERY_PLANE)
        self._plane_travel = math.inf

    def _planes_travel(self, steps: int) -> None:
        """Count the planes' travel along their normals over the next ``steps`` steps (at the control's
        velocities, which hold between host calls); before it could reach half the skin, every ball
        checks every plane until the next rebuild. With the balls' own half skin (the rebuild trigger)
        no ball outside a plane's skin at the rebuild can then reach it unchecked."""
        if self._plane_travel == math.inf:
            return
        c, m = self.control, self.model
        along_normal = np.einsum("ij,ij->i", c.facet_velocity[: m.facet_count], m.facet_normal)
        speed = float(np.abs(along_normal).max(initial=0.0))
        travel = self._plane_travel + steps * m.dt * speed
        if travel >= 0.5 * m.skin:
            self.check_every_plane()
        else:
            self._plane_travel = travel

    def _check_neighbors(self) -> None:
        s, m = self.state, self.model
        displacement, speed = read(s.motion, 0), read(s.motion, 1)
        if not (math.isfinite(displacement) and math.isfinite(speed)):
            raise FloatingPointError("particle positions or velocities are not finite")
        if m.periodic:
            # A pair across the top also moves apart by the third edge's change; the balls move with
            # the affine field too, at most |G| sz, and the edge at |G| sz (tdem.solver.periodic).
            displacement += 0.5 * s.cell.edge_drift()
            speed += 1.5 * float(np.linalg.norm(self.control.gradient)) * read(s.cell.cell, periodic.SZ)
        if s.needs_rebuild or displacement > 0.5 * m.skin:
            self.rebuild()
            # The speed record is empty until a step has run: check again after
            # one step rather than trusting it (it would read as "nothing moves").
            s.steps_to_check = 1
        else:
            margin = 0.5 * m.skin - displacement
            per_step = 2.0 * speed * m.dt
            steps = MAX_CHECK_INTERVAL if per_step <= 0.0 else int(0.25 * margin / per_step)
            s.steps_to_check = max(1, min(MAX_CHECK_INTERVAL, steps))
        s.motion[0] = 0.0  # two element writes: cheaper than a fill kernel launched from Python
        s.motion[1] = 0.0

    def step(self, count: int = 1) -> None:
        """Advance ``count`` steps: between neighbour checks, as graph runs of the step kernel."""
        s = self.state
        while count > 0:
            if s.steps_to_check <= 0 or s.needs_rebuild:
                self._check_neighbors()
            steps = min(count, s.steps_to_check)
            self._planes_travel(steps)
            if self.team:
                self._team().run({**self.step_arguments(), "steps": steps, "sync": self._team_sync, "zero": 0})
            else:
                self._graphs().run(self.step_arguments(), steps)
            s.steps_to_check -= steps
            s.step += steps
            count -= steps

    def _kernel(self):
        return stepping.step_kernel(self.model.law_key, self.state.rings.kind, self.model.periodic)

    def _team(self):
        kernel = stepping.team_kernel(self.model.law_key, self.state.rings.kind, self.model.periodic, self.team)
        return launcher(kernel)

    def _graphs(self) -> StepGraphs:
        return step_graphs(self.model.law_key, self.state.rings.kind, self.model.periodic)

    def step_arguments(self) -> dict:
        """The step kernel's arguments by name: the model's, the state's (its contact list is replaced at
        rebuilds) and the control's."""
        return {**self._model_arguments, **self.state.step_arguments(), **self.control.step_arguments()}

    def launch_step(self) -> None:
        """One direct launch of the step kernel with the current lists (no neighbour check)."""
        self._planes_travel(1)
        self._kernel()(**self.step_arguments())

    def scale_ball_radii(self, factor: float) -> None:
        """Grow (or shrink) every ball by ``factor`` and zero velocities (radius expansion)."""
        integrate.scale_radii_and_calm(self.state.pv, self.state.ps, self.model.ball_count, factor)
        self.search.min_cell = 2.0 * float(self.state.radii().max()) + self.model.skin
        self.state.needs_rebuild = True

    def set_friction(self, family_params: np.ndarray) -> None:
        """Replace the active contact-family table (e.g. frictionless radius expansion), (3, 7) f64."""
        self.control.family_params = family_params

    def unbalanced_force_ratio(self) -> float:
        """Mean |unbalanced force| over mean |contact force| (PFC mech.ratio.avg analogue) [-]."""
        b = self.model.ball_count
        net = np.linalg.norm(self.state.net_force.to_numpy()[:b], axis=1).mean()
        slots = self.state.slots
        forces = [np.linalg.norm(slots.force.to_numpy()[: slots.used()][slots.live()], axis=1)]
        facet_active = self.state.facet_active.to_numpy()[:b] == 1
        forces.append(np.linalg.norm(self.state.facet_force.to_numpy()[:b][facet_active], axis=1))
        all_forces = np.concatenate(forces)
        return float(net / all_forces.mean()) if all_forces.size and all_forces.mean() > 0 else math.inf

    def contact_count(self) -> int:
        """Active ball-ball and ball-pebble contacts."""
        return int(self.state.slots.live().sum())

    def facet_loads(self) -> np.ndarray:
        """(F, 3) f64 force the balls exert on each facet [N], from the last step (its cap grips included)."""
        planes = self.state.planes
        f = self.model.facet_count
        boundaries.plane_loads(planes.fv, self.model.ball_count, f, planes.block_load, planes.load)
        load = planes.load.to_numpy()[:f]
        if self.model.grip_count:
            self._sum_grip_loads()
            load = load + self.state.grips.load.to_numpy()[:f, 0]
        return load

    def _sum_grip_loads(self) -> None:
        """CapGrips.load, summed now from the last step's slot loads (see boundaries.grip_loads)."""
        s, m = self.state, self.model
        launcher(boundaries.grip_loads_kernel(m.law_key))(s.ps, self.control.params, s.slots.sl, s.slots.si,
                                                          s.reverse.rev, m.grip_cap, s.grips.load, m.grip_start,
                                                          m.grip_count, m.facet_count)

    def cell_sums(self) -> tuple[np.ndarray, float]:
        """A periodic cell's contacts now: ((3, 3) sum of f (x) d [N m], the servo's stiffness sum [N m^2])
        in one launch and one read-back (tdem.solver.periodic.CellStress)."""
        return self._cell_stress.sums(self)

    def facet_point(self, index: int) -> np.ndarray:
        """(3,) current point of facet ``index`` [m] (one element read, no kernel launch)."""
        return read_vector(self.state.planes.fg, index, boundaries.POINT)

    def cap_state(self, cap: int, other_cap: int) -> tuple[float, float, float]:
        """(z load of the balls on facet ``cap`` [N], summed normal stiffness of its contacts, each the
        ball-facet law's kn under the active family table [N/m], z distance from ``other_cap`` [m]) in one
        launch (two with cap grips) and three element reads: the servo's every few steps, where a
        to_numpy would cost 0.5 ms."""
        planes, grips = self.state.planes, self.model.grip_count > 0
        if grips:  # the cap's glued balls or ridges carry part of its load
            self._sum_grip_loads()
        launcher(boundaries.cap_state_kernel(self.model.law_key))(
            planes.fv, planes.fa, planes.fg, self.state.ps, self.control.params, self.model.ball_count, cap,
            other_cap, planes.block_load, self.state.grips.load, int(grips), self._servo_out)
        load, stiffness, height = (read(self._servo_out, k) for k in range(3))
        return load, stiffness, height

    def device_bytes(self) -> int:
        """Bytes of the solver's device arrays (state, contact list, reverse list, cell grid, boundaries)."""
        s = self.state
        arrays = [s.px, s.pv, s.ps, s.motion, s.slots.start, s.slots.count, s.slots.sv, s.slots.sl, s.slots.si,
                  s.reverse.rev, s.reverse.first, s.reverse.block_offset, s.planes.fg, s.planes.fv, s.planes.fa,
                  s.planes.near, s.planes.block_load, s.rings.rv, s.rings.bv, s.rings.bi, s.rings.block,
                  self.model.pebble_offset, self.model.ring_mass, s.slots.image, s.cell.cell, s.cell.unwrap]
        grid = self.search.grid
        if grid is not None:
            arrays += [grid.cell_of, grid.cell_start, grid.cell_fill, grid.block_offset, grid.cell_particles]
        if self.search.stash is not None:
            arrays += self.search.stash.arrays()
        if self.search.found is not None:
            arrays.append(self.search.found)
        total = 0
        for a in arrays:
            components = 3 if isinstance(a, ti.lang.matrix.VectorNdarray) else 1
            element = 4 if a.dtype in (ti.i32, ti.f32) else 8
            total += int(np.prod(a.shape)) * components * element
        return total

    def restore(self, arrays: dict[str, np.ndarray]) -> None:
        """Load a state exported by State.to_arrays and continue from it exactly."""
        self.state.load_arrays(arrays)
        self.state.reverse = self.search.reverse_for(self.state.slots, self.state.reverse)
        self.search.min_cell = 2.0 * float(self.state.radii().max()) + self.model.skin
        self.check_every_plane()  # the mask is not part of a checkpoint

    def export_arrays(self) -> dict[str, np.ndarray]:
        """Everything a checkpoint needs, as exact numpy copies: the state (with the radii, masses
        and inertias generation grew), the active family table and the control the stages set."""
        c = self.control
        out = self.state.to_arrays()
        out.update(control_family_params=c.family_params, control_facet_velocity=c.facet_velocity.copy(),
                   control_grip_shift=c.grip_shift.copy(), control_ring_drive=c.ring_drive.copy(),
                   control_gravity=np.array(c.gravity, np.float64),
                   control_rings_free=np.array([int(c.rings_free)], np.int64))
        if self.model.periodic:
            out["control_gradient"] = c.gradient
        return out

    def import_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Continue exactly from ``export_arrays`` output (of a simulation of the same model shape)."""
        c = self.control
        c.family_params = arrays["control_family_params"]
        for index, velocity in enumerate(np.asarray(arrays["control_facet_velocity"]).reshape(-1, 3)):
            c.set_facet_velocity(index, velocity)
        for index, shift in enumerate(np.asarray(arrays.get("control_grip_shift", c.grip_shift)).reshape(-1, 3)):
            c.set_grip_shift(index, shift)
        # A checkpoint written before rings could be driven holds none: every ring then stood still or was free.
        c.set_ring_drive(np.asarray(arrays.get("control_ring_drive", np.zeros_like(c.ring_drive))).reshape(-1, 3))
        c.gravity = tuple(float(g) for g in arrays["control_gravity"])
        c.rings_free = bool(arrays["control_rings_free"][0])
        if self.model.periodic:
            c.gradient = arrays["control_gradient"]
        self.restore(arrays)


def make_simulation(model: Model, position: np.ndarray, velocity: np.ndarray, spin: np.ndarray,
                    facet_point: np.ndarray, facet_velocity: np.ndarray, *, gravity=(0.0, 0.0, 0.0),
                    rings_free: bool = True) -> Simulation:
    """A simulation of ``model`` from initial arrays; the control starts with the model's Table 1."""
    state = State(model, position, velocity, spin, facet_point)
    control = Control(facet_velocity, gravity=gravity, rings_free=rings_free, family_params=model.family_params,
                      ring_count=model.ring_count)
    return Simulation(model, state, control)


def from_config(config: Config) -> Simulation:
    """A simulation of the config's explicitly listed balls and facets."""
    balls = config.balls
    model = build_model(config, np.array([b.radius for b in balls]), np.array([b.density for b in balls]))
    return make_simulation(model, np.array([b.position for b in balls]), np.array([b.velocity for b in balls]),
                           np.array([b.angular_velocity for b in balls]),
                           np.array([f.point for f in config.facets]).reshape(-1, 3),
                           np.array([f.velocity for f in config.facets]).reshape(-1, 3),
                           gravity=tuple(config.simulation.gravity))
