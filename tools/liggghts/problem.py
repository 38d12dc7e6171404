"""The shared problem of tools/liggghts_validate.py: material, packing, and the files both codes read.

One packing (positions, radii, types, box) is generated once per seed with tdem and stored as
packing.npz; tdem starts from those arrays, LIGGGHTS 3.8 from the same numbers written to a
``read_data`` file (%.17g, so both read the same doubles). Walls are the six faces of a box
[0, L] x [0, L] x [0, H]: planes in tdem, two-triangle STL meshes in LIGGGHTS (a mesh wall reports
its force through fix mesh/surface/stress and its contacts through compute wall/gran/local).

The shear glues the packing's top layer to the lid (``glued_mask``): in tdem those balls become cap
grips of the lid (tdem.solver.boundaries.CapGrips: kinematic spheres at a fixed offset from the
lid's point, met with the ball_facet family, mass GRIP_MASS), in LIGGGHTS atoms of their own types
that ``fix move`` carries at the lid's velocity, kept off the walls, gravity and one another, met
with the same per-type-pair constants.

Contact law on both sides: constant stiffness per contact type (tdem rrlinear's kn = pi E r_min^2 / L
is constant for a pair of sizes: LIGGGHTS hooke/stiffness gets it per atom-type pair), ks = kn / kratio,
Coulomb friction, rolling spring kr = ks Rbar^2 capped at mu_r Rbar F_n (LIGGGHTS epsd2: kt reff^2,
capped at rmu reff |F_n|), normal viscous damping as the same critical ratio (LIGGGHTS gamman given
as 2 beta sqrt(kn / meff) per type pair, multiplied by meff inside), no shear damping, no tension
(tdem dp_mode 1, LIGGGHTS limitForce on), no local damping, gravity -9.81 z.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import tomllib
from dataclasses import dataclass

import numpy as np

DENSITY = 2650.0
GRAVITY = 9.81
DT = 2.0e-6
# Contact families (tdem names): modulus E [Pa] such that a 1 mm ball-ball contact has kn = 1e4 N/m.
EMOD_BB = 2.0e4 / (math.pi * 1.0e-3)
EMOD_BF = EMOD_BB
KRATIO = 1.5
FRIC_BB, FRIC_BF = 0.5, 0.3
RR_BB, RR_BF = 0.1, 0.1
DAMP_N = 0.3  # normal critical damping ratio beta_n (both families)
MONO_RADIUS = (1.0e-3,)
MIX_RADII = (0.8e-3, 1.2e-3)  # two sizes, half the balls each
POROSITY_GUESS = 0.40
WALL_NAMES = ("xlo", "xhi", "ylo", "yhi", "floor", "lid")
WALL_NORMALS = np.array([(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)], float)
LID, FLOOR = 5, 4
PRESTRESS = 2.0e3  # lid stress the generation's servo aims at [Pa]
GLUE_DEPTH = 2.0  # the shear glues to the lid each ball whose centre lies within this x the largest radius of it
GRIP_MASS = 1.0e20  # a glued ball's mass [kg], tdem's (tdem.solver.model.GRIP_MASS): m1 m2 / (m1 + m2) is the ball's
DECKS = os.path.join(os.path.dirname(os.path.abspath(__file__)))


def liggghts_binary() -> str | None:
    """The LIGGGHTS executable on PATH (Debian's package installs ``liggghts``), or None."""
    for name in ("liggghts", "lmp_auto", "lmp_serial", "lmp_mpi"):
        path = shutil.which(name)
        if path:
            return path
    return None


def kn_ball_ball(r1: float, r2: float) -> float:
    """tdem rrlinear: kn = pi E min(r1, r2)^2 / (r1 + r2) [N/m]."""
    return math.pi * EMOD_BB * min(r1, r2) ** 2 / (r1 + r2)


def kn_ball_facet(r: float) -> float:
    """tdem rrlinear against a facet (no curvature): kn = pi E r^2 / r = pi E r [N/m]."""
    return math.pi * EMOD_BF * r


def mass_of(r: float) -> float:
    return 4.0 / 3.0 * math.pi * r**3 * DENSITY


@dataclass
class Packing:
    position: np.ndarray  # (N, 3) [m]
    radius: np.ndarray  # (N,) [m]
    kind: np.ndarray  # (N,) 0-based size index (LIGGGHTS atom type - 1)
    sizes: tuple  # radius of each size [m]
    side: float  # box side L [m]
    height: float  # lid height at the start [m] (touching the highest ball)

    def save(self, path: str) -> None:
        np.savez(path, position=self.position, radius=self.radius, kind=self.kind, sizes=np.array(self.sizes),
                 side=self.side, height=self.height)

    @classmethod
    def load(cls, path: str) -> "Packing":
        d = np.load(path)
        return cls(d["position"], d["radius"], d["kind"], tuple(float(s) for s in d["sizes"]), float(d["side"]),
                   float(d["height"]))

    def wall_points(self, height: float | None = None) -> np.ndarray:
        L, h = self.side, self.height if height is None else height
        return np.array([(0, 0, 0), (L, 0, 0), (0, 0, 0), (0, L, 0), (0, 0, 0), (0, 0, h)], float)


def config_text(local_damping: float, walls: np.ndarray, reorder: bool = False) -> str:
    facets = "".join(f'[[facets]]\nname = "{name}"\npoint = {list(map(float, p))}\nnormal = {list(map(float, n))}\n'
                     for name, p, n in zip(WALL_NAMES, walls, WALL_NORMALS))
    return f"""
[simulation]
dt = {DT!r}
gravity = [0.0, 0.0, {-GRAVITY!r}]
[damping]
local = {local_damping!r}
[contact.ball_ball]
emod = {EMOD_BB!r}
kratio = {KRATIO!r}
fric = {FRIC_BB!r}
rr_fric = {RR_BB!r}
dp_nratio = {DAMP_N!r}
dp_sratio = 0.0
dp_mode = 1
[contact.ball_facet]
emod = {EMOD_BF!r}
kratio = {KRATIO!r}
fric = {FRIC_BF!r}
rr_fric = {RR_BF!r}
dp_nratio = {DAMP_N!r}
dp_sratio = 0.0
dp_mode = 1
[neighbors]
reorder = {"true" if reorder else "false"}
[[stages]]
kind = "cycle"
steps = 1
""" + facets


def glued_mask(packing: Packing) -> np.ndarray:
    """(N,) bool: the balls the shear glues to the lid, those whose centre lies within GLUE_DEPTH x the
    largest radius below it (one layer)."""
    return packing.position[:, 2] > packing.height - GLUE_DEPTH * max(packing.sizes)


def tdem_simulation(packing: Packing, *, velocity=None, spin=None, local_damping: float = 0.0,
                    walls: np.ndarray | None = None, gravity: float = GRAVITY, glued: np.ndarray | None = None):
    """A tdem Simulation of the packing in its box (balls kept in the given order: ids = indices).

    ``glued`` (N,) bool: those balls become grips of the lid (tdem.apparatus.grips.GripGeometry, at
    their offset from the lid's point); the other balls keep their order, ids 0 .. N - G - 1."""
    from tdem import config
    from tdem.solver.model import build_model
    from tdem.solver.simulation import make_simulation

    walls = packing.wall_points() if walls is None else walls
    problems: list[str] = []
    cfg = config.build(config.Config, tomllib.loads(config_text(local_damping, walls)), "", problems)
    assert not problems, problems
    n = len(packing.radius)
    zeros = np.zeros((n, 3))
    velocity = zeros if velocity is None else velocity
    spin = zeros if spin is None else spin
    if glued is None or not glued.any():
        model = build_model(cfg, packing.radius, np.full(n, DENSITY))
        return make_simulation(model, packing.position, velocity, spin, walls, np.zeros((6, 3)),
                               gravity=(0.0, 0.0, -gravity))
    from tdem.apparatus.grips import GripGeometry
    from tdem.solver.model import GRIP_MASS as TDEM_GRIP_MASS

    assert TDEM_GRIP_MASS == GRIP_MASS, "the LIGGGHTS data file writes GRIP_MASS for tdem's"
    free = ~glued
    thickness = np.zeros(len(walls))
    thickness[LID] = float(np.max(packing.height - packing.position[glued, 2] + packing.radius[glued]))
    grips = GripGeometry(offset=packing.position[glued] - walls[LID], radius=packing.radius[glued],
                         cap=np.full(int(glued.sum()), LID, np.int32), kind="glued", thickness=thickness)
    model = build_model(cfg, packing.radius[free], np.full(int(free.sum()), DENSITY), grips=grips)
    position = np.concatenate([packing.position[free], packing.position[glued]])
    motion = np.zeros_like(position)
    motion[: int(free.sum())] = velocity[free]
    turn = np.zeros_like(position)
    turn[: int(free.sum())] = spin[free]
    return make_simulation(model, position, motion, turn, walls, np.zeros((6, 3)), gravity=(0.0, 0.0, -gravity))


def generate(n: int, seed: int, mix: bool) -> Packing:
    """A dense bed under a confining lid, made by tdem once per seed: balls on a jittered lattice in
    the box fall frictionless under 10 g with local damping 0.7 and rest under 1 g; the lid then
    comes down until it carries PRESTRESS and the bed rests again. Velocities and contact history
    are dropped: both codes start from these positions, radii and lid height. Taichi must be
    initialised."""
    from tdem.solver.laws import FRIC, RR_FRIC

    rng = np.random.default_rng(seed)
    sizes = MIX_RADII if mix else MONO_RADIUS
    kind = np.arange(n) % len(sizes)
    rng.shuffle(kind)
    radius = np.array(sizes)[kind]
    solid = float(np.sum(4.0 / 3.0 * math.pi * radius**3))
    side = (solid / (1.0 - POROSITY_GUESS)) ** (1.0 / 3.0)
    spacing = 2.1 * max(sizes)
    per_axis = int(side // spacing)
    layers = int(math.ceil(n / per_axis**2))
    i, j, k = np.meshgrid(np.arange(per_axis), np.arange(per_axis), np.arange(layers), indexing="ij")
    sites = np.stack([i.ravel(), j.ravel(), k.ravel()], 1)[: n].astype(float)
    margin = 0.5 * (side - per_axis * spacing)
    position = margin + (sites + 0.5) * spacing
    position[:, 2] = (sites[:, 2] + 0.5) * spacing
    slack = 0.5 * spacing - radius
    position += rng.uniform(-1, 1, (n, 3)) * 0.9 * slack[:, None]
    top = float((position[:, 2] + radius).max()) + spacing
    sim = tdem_simulation(Packing(position, radius, kind, tuple(sizes), side, top), gravity=10 * GRAVITY)
    frictionless = sim.control.family_params.copy()
    frictionless[:, FRIC] = 0.0
    frictionless[:, RR_FRIC] = 0.0
    sim.set_friction(frictionless)
    fall = math.sqrt(2.0 * top / (10 * GRAVITY))  # free fall from the top, undamped
    sim.step(int(1.2 * fall / DT))
    sim.model.local_damping = 0.7  # a plain number the step reads at each launch
    sim.control.gravity = (0.0, 0.0, -GRAVITY)
    sim.step(6000)
    # the lid: from the highest ball's top down under a servo
    position = sim.state.position.to_numpy()[:n]
    lid = float((position[:, 2] + radius).max())
    sim = tdem_simulation(Packing(position, radius, kind, tuple(sizes), side, lid), local_damping=0.7)
    sim.set_friction(frictionless)
    speed = 0.04 * lid / (10000 * DT)  # at most 4 % strain in 10000 steps
    # A proportional servo on the host, every 100 steps, ends the generation: 400 updates, more until
    # the lid carries at least half of PRESTRESS (a ball still in flight may have set the lid's
    # start far above the bed).
    for update in range(4000):
        error = 1.0 - sim.facet_loads()[LID][2] / side**2 / PRESTRESS
        if update >= 400 and error < 0.5:
            break
        sim.control.set_facet_velocity(LID, np.array([0.0, 0.0, -speed * float(np.clip(error, -1.0, 1.0))]))
        sim.step(100)
    print(f"  generated: lid stress {sim.facet_loads()[LID][2] / side**2:.4g} Pa, Z {2 * sim.contact_count() / n:.2f}")
    position = sim.state.position.to_numpy()[:n]
    lid = float(sim.facet_point(LID)[2])
    assert np.all(position[:, :2] > 0) and np.all(position[:, :2] < side), "a ball left the box"
    return Packing(position, radius, kind, tuple(sizes), side, lid)


# ---------------------------------------------------------------------------------------------
# LIGGGHTS input files


def _matrix(values) -> str:
    return " ".join(repr(float(v)) for v in np.asarray(values, float).ravel())


def atom_types(packing: Packing, glued: bool) -> tuple[int, int]:
    """(number of atom types, the walls' type): the sizes 1 .. S, with ``glued`` the glued balls'
    S + 1 .. 2 S (one per size), the walls' last."""
    s = len(packing.sizes)
    t = 2 * s + 1 if glued else s + 1
    return t, t


def write_materials(packing: Packing, path: str, glued: bool = False) -> None:
    """fix property/global lines: per atom-type pair kn, kt, gamman (per unit meff), friction,
    rolling friction; the last type is the walls'. With ``glued``, a ball meets a glued ball as tdem
    meets a cap grip: the ball_facet family's constants with the ball-ball geometry (kn = pi E_bf
    r_min^2 / (r1 + r2)) and the ball's mass as meff; a glued ball meets a wall with no stiffness and
    no dashpot (tdem's planes meet balls only, and a mesh wall in LIGGGHTS 3.8 meets every atom:
    fix neighlist/mesh keeps the group it was made with, all). Then the groups: ``mobile`` (the
    balls the integrator and gravity act on) and, with ``glued``, ``glued``, whose pairs among
    themselves are excluded."""
    sizes = packing.sizes
    s = len(sizes)
    t, wall = atom_types(packing, glued)
    kn = np.ones((t, t))
    meff = np.ones((t, t))
    fric = np.zeros((t, t))
    rr = np.zeros((t, t))

    def size_of(a: int) -> int | None:  # 0-based type -> size index, None for the walls
        return None if a == wall - 1 else a % s

    for a in range(t):
        for b in range(t):
            sa, sb = size_of(a), size_of(b)
            ball_a, ball_b = a < s, b < s
            if ball_a and ball_b:
                kn[a, b] = kn_ball_ball(sizes[sa], sizes[sb])
                ma, mb = mass_of(sizes[sa]), mass_of(sizes[sb])
                meff[a, b] = ma * mb / (ma + mb)
                fric[a, b], rr[a, b] = FRIC_BB, RR_BB
            elif ball_a != ball_b and sa is not None and sb is not None:  # a ball and a glued ball
                r1, r2 = sizes[sa], sizes[sb]
                kn[a, b] = math.pi * EMOD_BF * min(r1, r2) ** 2 / (r1 + r2)
                meff[a, b] = mass_of(sizes[sa] if ball_a else sizes[sb])
                fric[a, b], rr[a, b] = FRIC_BF, RR_BF
            elif ball_a or ball_b:  # a ball and a wall
                r = sizes[sa if ball_a else sb]
                kn[a, b] = kn_ball_facet(r)
                meff[a, b] = mass_of(r)
                fric[a, b], rr[a, b] = FRIC_BF, RR_BF
            elif (sa is None) != (sb is None):  # a glued ball and a wall: no force at all (kn = kt = gamman = 0)
                kn[a, b] = 0.0  # LIGGGHTS 3.8's mesh walls meet every atom whatever fix wall/gran's group says
            # else glued-glued (excluded below) and wall-wall: never met
    gamman = 2.0 * DAMP_N * np.sqrt(kn / meff)
    lines = [
        f"fix m1 all property/global youngsModulus peratomtype {' '.join(['1e7'] * t)}",
        f"fix m2 all property/global poissonsRatio peratomtype {' '.join(['0.3'] * t)}",
        f"fix m3 all property/global kn peratomtypepair {t} {_matrix(kn)}",
        f"fix m4 all property/global kt peratomtypepair {t} {_matrix(kn / KRATIO)}",
        f"fix m5 all property/global gamman peratomtypepair {t} {_matrix(gamman)}",
        f"fix m6 all property/global gammat peratomtypepair {t} {_matrix(np.zeros((t, t)))}",
        f"fix m7 all property/global coefficientFriction peratomtypepair {t} {_matrix(fric)}",
        f"fix m8 all property/global coefficientRollingFriction peratomtypepair {t} {_matrix(rr)}",
        f"variable walltype equal {wall}",
        f"group mobile type {' '.join(str(a + 1) for a in range(s))}",
    ]
    if glued:
        lines += [f"group glued type {' '.join(str(s + a + 1) for a in range(s))}",
                  "neigh_modify exclude group glued glued"]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def write_data(packing: Packing, path: str, velocity=None, spin=None, top: float | None = None,
               glued: np.ndarray | None = None, reach: float = 0.0) -> None:
    """A read_data file of the packing (atom_style granular: id type diameter density x y z). A glued
    ball gets its size's glued type and the density that makes its mass GRIP_MASS; ``reach`` widens
    the box in x (room for the glued balls to travel)."""
    n = len(packing.radius)
    L = packing.side
    top = packing.height * 1.5 if top is None else top
    pad = 0.1 * L
    types, _ = atom_types(packing, glued is not None)
    out = ["LIGGGHTS data file written by tools/liggghts_validate.py", "", f"{n} atoms",
           f"{types} atom types", "",
           f"{-pad - reach:.17g} {L + pad + reach:.17g} xlo xhi", f"{-pad:.17g} {L + pad:.17g} ylo yhi",
           f"{-pad:.17g} {top + pad:.17g} zlo zhi", "",
           "Atoms", ""]
    for i in range(n):
        x, y, z = packing.position[i]
        kind, density = packing.kind[i] + 1, DENSITY
        if glued is not None and glued[i]:
            kind += len(packing.sizes)
            density = GRIP_MASS / (4.0 / 3.0 * math.pi * float(packing.radius[i]) ** 3)
        out.append(f"{i + 1} {kind} {2.0 * packing.radius[i]:.17g} {density:.17g} {x:.17g} {y:.17g} {z:.17g}")
    if velocity is not None or spin is not None:
        v = np.zeros((n, 3)) if velocity is None else velocity
        w = np.zeros((n, 3)) if spin is None else spin
        out += ["", "Velocities", ""]
        for i in range(n):
            out.append(f"{i + 1} " + " ".join(f"{c:.17g}" for c in (*v[i], *w[i])))
    with open(path, "w") as f:
        f.write("\n".join(out) + "\n")


def _stl(path: str, name: str, corners) -> None:
    """A rectangle as two triangles (corners in order around it)."""
    a, b, c, d = (np.asarray(p, float) for p in corners)
    tris = [(a, b, c), (a, c, d)]
    lines = [f"solid {name}"]
    for tri in tris:
        normal = np.cross(tri[1] - tri[0], tri[2] - tri[0])
        normal /= np.linalg.norm(normal)
        lines += [f"facet normal {normal[0]:.17g} {normal[1]:.17g} {normal[2]:.17g}", "outer loop"]
        lines += [f"vertex {p[0]:.17g} {p[1]:.17g} {p[2]:.17g}" for p in tri]
        lines += ["endloop", "endfacet"]
    lines.append(f"endsolid {name}")
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def write_walls(packing: Packing, folder: str, wall_top: float, lid_reach: float = 0.0) -> None:
    """Six STL rectangles: the side walls and the floor span the box up to wall_top; the lid spans
    the box at the packing's height, ``lid_reach`` wider on each side in x (room to shear)."""
    L, h, e = packing.side, packing.height, lid_reach
    _stl(os.path.join(folder, "xlo.stl"), "xlo", [(0, 0, 0), (0, L, 0), (0, L, wall_top), (0, 0, wall_top)])
    _stl(os.path.join(folder, "xhi.stl"), "xhi", [(L, 0, 0), (L, 0, wall_top), (L, L, wall_top), (L, L, 0)])
    _stl(os.path.join(folder, "ylo.stl"), "ylo", [(0, 0, 0), (0, 0, wall_top), (L, 0, wall_top), (L, 0, 0)])
    _stl(os.path.join(folder, "yhi.stl"), "yhi", [(0, L, 0), (L, L, 0), (L, L, wall_top), (0, L, wall_top)])
    _stl(os.path.join(folder, "floor.stl"), "floor", [(0, 0, 0), (L, 0, 0), (L, L, 0), (0, L, 0)])
    _stl(os.path.join(folder, "lid.stl"), "lid", [(-e, 0, h), (-e, L, h), (L + e, L, h), (L + e, 0, h)])


def run_liggghts(deck: str, folder: str, variables: dict, procs: int = 1, log=None) -> None:
    """Run a deck of tools/liggghts in ``folder`` with -var NAME VALUE for each variable."""
    exe = liggghts_binary()
    if exe is None:
        raise RuntimeError("LIGGGHTS is not installed (apt-get install liggghts openmpi-bin)")
    shutil.copy(os.path.join(DECKS, "setup.in"), os.path.join(folder, "setup.in"))
    shutil.copy(os.path.join(DECKS, deck), os.path.join(folder, deck))
    cmd = [exe, "-in", deck, "-echo", "none", "-log", "log.liggghts"]
    for key, value in variables.items():
        cmd += ["-var", key, str(value)]
    if shutil.which("stdbuf"):  # LIGGGHTS' error message is in its buffered screen output, which MPI_Abort drops
        cmd = ["stdbuf", "-o0", "-e0"] + cmd
    if procs > 1:
        cmd = ["mpirun", "--allow-run-as-root", "--oversubscribe", "-np", str(procs)] + cmd
    proc = subprocess.run(cmd, cwd=folder, capture_output=True, text=True)
    if proc.returncode != 0:
        tail = ""
        logfile = os.path.join(folder, "log.liggghts")
        if os.path.exists(logfile):
            with open(logfile) as f:
                tail = "".join(f.readlines()[-15:])
        raise RuntimeError(f"LIGGGHTS failed in {folder} (rc {proc.returncode}):\n{proc.stdout[-2000:]}"
                           f"{proc.stderr[-2000:]}\n{tail}")
