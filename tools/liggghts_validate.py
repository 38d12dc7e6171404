"""tdem against LIGGGHTS 3.8 on one shared problem: the same packing, walls and contact law in both.

Three comparisons of increasing reach (docs/explanation/validation.md, "Against LIGGGHTS"):

- one-step: from the same state (positions, random velocities and spins, no history) every
  ball-ball contact's force and torque and every ball-wall force after one step, per contact;
- compression: oedometric loading by the lid to a strain and unloading, per seed in both codes:
  lid stress, lateral wall stress and coordination number against strain;
- shear: the packing's top layer is glued to the lid (a rough lid: the packing is sheared, not the
  lid's contact); a servo holds the lid's vertical stress at SHEAR_TARGET, at rest and then while
  the lid moves sideways by SHEAR_DISPLACEMENT. The servo is one law on both sides, updated every
  step: v_z = G (e + sum(e dt) / T_i), clipped to +-v_max, e = sigma - target (servo_velocity here,
  variables in tools/liggghts/shear.in). Stress ratio tau / sigma on the lid and volumetric strain
  (lid height change / height at the shear's start) against the lid's displacement, the mean of
  each code over the seeds against their spread; the servo's hold of sigma; the profile of the
  balls' displacement over the height.

    python tools/liggghts_validate.py [--n N] [--seed S] [--seeds K] [--mix]
        [--case one-step|compression|shear|all] [--out DIR] [--procs P] [--reuse]

Prints each comparison's figure and pass/fail; the last line is ``K/M comparisons within
tolerance``. Writes liggghts-<case>.png per case (liggghts-<case>-mix.png with --mix) into --out,
and each run's files below it.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from liggghts import problem  # noqa: E402
from liggghts.problem import DT, LID, Packing  # noqa: E402

# Tolerances, fixed before any comparison was run (the reasons: docs, "Against LIGGGHTS").
ONE_STEP_TOL = 1.0e-9  # max |dF| / max |F|: round-off of overlaps (~1e-7 m) taken between 1e-2 m coordinates
COMPRESSION_TOL = 0.05  # per seed, |d sigma| / peak sigma over the whole loading-unloading record
COORDINATION_TOL = 0.03  # per seed, |dZ| / Z at the peak
STRAIN = 0.01  # compression strain of the lid [-]
LOAD_STEPS = 20000  # steps of loading (and as many of unloading)
# The shear (docs, "Against LIGGGHTS": the servo's law and why these numbers)
SHEAR_TARGET = 2.0e4  # vertical stress the lid's servo holds [Pa]
SERVO_GAIN = 1.0e-5  # G: lid z velocity per Pa of stress error [m/(s Pa)]
SERVO_TI = 0.002  # T_i: the integral action's time [s]
SERVO_VMAX = 0.02  # the servo's speed limit [m/s]
CONSOLIDATION_STEPS = 10000  # at rest under the servo before the shear
SHEAR_DISPLACEMENT = 3.0e-3  # lid travel in x [m] (1.5 mean diameters)
SHEAR_STEPS = 60000  # 25 mm/s
SHEAR_TOL = 1.0  # the codes' gap in a shear curve over the record, in units of the larger code's spread over seeds
SERVO_HOLD = 0.02  # |sigma - target| / target the servo must keep in the shear, in both codes
PROFILE_BINS = 11  # height bins of the displacement profile (about a mean diameter each)
EVERY = 200  # steps between records
REUSE = False  # --reuse: take each run's stored records.npz instead of running it again
ROLLING_IN_DUMP = 2.0  # rolling increments in a torque LIGGGHTS dumps (see one_step)
ONE_STEP_SPEED = 1.0e-4  # random velocities [m/s] and spins [rad/s] x 1e3 of the one-step state


def packing_for(n: int, seed: int, mix: bool, out: str) -> tuple[Packing, str]:
    """The seed's packing, generated once and kept as packing.npz in its folder."""
    folder = os.path.join(out, f"{'mix' if mix else 'mono'}-n{n}-seed{seed}")
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, "packing.npz")
    if not os.path.exists(path):
        t0 = time.perf_counter()
        problem.generate(n, seed, mix).save(path)
        print(f"  packing {folder}: generated in {time.perf_counter() - t0:.0f} s", flush=True)
    return Packing.load(path), folder


def prepare_liggghts(packing: Packing, folder: str, *, velocity=None, spin=None, lid_reach: float = 0.0) -> None:
    top = packing.height * 1.2
    problem.write_data(packing, os.path.join(folder, "data.lmp"), velocity, spin, top=top)
    problem.write_materials(packing, os.path.join(folder, "materials.in"))
    problem.write_walls(packing, folder, top, lid_reach)


def skin_of(packing: Packing) -> float:
    return 0.2 * min(packing.sizes)


# ---------------------------------------------------------------------------------------------
# one step


def read_local_dump(path: str) -> np.ndarray:
    """The entries of the last timestep of a LIGGGHTS local dump."""
    with open(path) as f:
        lines = f.read().splitlines()
    last = max(i for i, line in enumerate(lines) if line.startswith("ITEM: ENTRIES"))
    rows = [list(map(float, line.split())) for line in lines[last + 1:] if line.strip()]
    return np.array(rows).reshape(len(rows), -1)


def one_step(packing: Packing, folder: str, seed: int, procs: int) -> dict:
    """Forces of one step from the same state in both codes, per contact."""
    n = len(packing.radius)
    rng = np.random.default_rng(seed + 1000)
    velocity = rng.normal(0.0, ONE_STEP_SPEED, (n, 3))
    spin = rng.normal(0.0, ONE_STEP_SPEED * 1.0e3, (n, 3))
    run = os.path.join(folder, "one-step")
    os.makedirs(run, exist_ok=True)
    prepare_liggghts(packing, run, velocity=velocity, spin=spin)
    problem.run_liggghts("onestep.in", run, {"dt": DT, "skin": skin_of(packing)}, procs)

    sim = problem.tdem_simulation(packing, velocity=velocity, spin=spin)
    sim.step(1)
    owner, partner, slot = sim.state.live_pairs()
    t_force = sim.state.slots.force.to_numpy()[slot]  # on the partner
    t_torque = sim.state.slots.torque.to_numpy()[slot]  # on the partner
    x, r = packing.position, packing.radius
    branch = x[partner] - x[owner]
    dist = np.linalg.norm(branch, axis=1)
    normal = branch / dist[:, None]
    overlap = r[owner] + r[partner] - dist
    arm_owner = (r[owner] - 0.5 * overlap)[:, None] * normal
    arm_partner = -(r[partner] - 0.5 * overlap)[:, None] * normal
    moment = t_torque - np.cross(arm_partner, t_force)  # rolling moment on the partner
    # LIGGGHTS' compute pair/gran/local evaluates the pair once more for its output without keeping
    # the history, and its epsd2 rolling model adds an increment whatever the flags say: the torque
    # it reports holds the rolling moment of the step twice (the moment applied to the balls holds
    # it once: docs/explanation/validation.md, "Against LIGGGHTS"). Compare the dumped torque with what that gives.
    torque_partner = np.cross(arm_partner, t_force) + ROLLING_IN_DUMP * moment
    torque_owner = -(np.cross(arm_owner, t_force) + ROLLING_IN_DUMP * moment)
    lo, hi = np.minimum(owner, partner), np.maximum(owner, partner)
    # tdem, keyed by (lo, hi): force on the higher id, torque on each
    on_hi = np.where((partner == hi)[:, None], t_force, -t_force)
    tq_lo = np.where((owner == lo)[:, None], torque_owner, torque_partner)
    tq_hi = np.where((partner == hi)[:, None], torque_partner, torque_owner)
    moment_size = np.linalg.norm(moment, axis=1)
    tdem = {(int(a), int(b)): (on_hi[k], tq_lo[k], tq_hi[k], normal[k] * (1 if owner[k] == a else -1), overlap[k],
                               velocity[b] - velocity[a], moment_size[k])
            for k, (a, b) in enumerate(zip(lo, hi))}

    pairs = read_local_dump(os.path.join(run, "pairs.dump"))  # pos_i pos_j id_i id_j flag force_i torque_i
    ligg = {}
    for row in pairs:
        i, j = int(row[6]) - 1, int(row[7]) - 1
        force_i, torque_i = row[9:12], row[12:15]
        a, b = min(i, j), max(i, j)
        on_hi = force_i if i == b else -force_i
        ligg[(a, b)] = (on_hi, torque_i, i)
    common = sorted(set(tdem) & set(ligg))
    only_tdem, only_ligg = len(set(tdem) - set(ligg)), len(set(ligg) - set(tdem))
    scale = max(np.abs(np.array([tdem[k][0] for k in tdem])).max(), 1e-300)
    # Contacts the two codes treat differently by design: tdem loads only the share of the step
    # spent in contact when the approach of this step exceeds the overlap (PFC's active fraction),
    # and the Coulomb limits differ (tdem: fric x spring force, LIGGGHTS: fric x |spring + dashpot|).
    excluded = roll_limited = at_limit = at_t = at_l = 0
    fric_t = fric_l = -np.inf  # max of |F_t| - fric F_n^l (tdem), |F_t| - fric |F_n| (LIGGGHTS), / max |F|
    f_err, n_err, t_err, rows = 0.0, 0.0, 0.0, []
    for key in common:
        f_t, tq_lo, tq_hi, nrm, delta, dv, m_size = tdem[key]
        f_l, tq_l, i = ligg[key]
        approach = -dv.dot(nrm) * DT
        fn_t = f_t.dot(nrm)
        ft_t = np.linalg.norm(f_t - fn_t * nrm)
        a, b = key
        k_n = problem.kn_ball_ball(packing.radius[a], packing.radius[b])
        limit = problem.FRIC_BB * min(k_n * delta, abs(fn_t))
        if approach > delta or ft_t >= limit * (1 - 1e-6):
            excluded += 1
            if approach <= delta:  # near a Coulomb limit: each code at or below its own
                ft_l = np.linalg.norm(f_l - f_l.dot(nrm) * nrm)
                over_t = (ft_t - problem.FRIC_BB * k_n * delta) / scale
                over_l = (ft_l - problem.FRIC_BB * abs(f_l.dot(nrm))) / scale
                fric_t, fric_l = max(fric_t, over_t), max(fric_l, over_l)
                at_t += abs(over_t) < 1e-12
                at_l += abs(over_l) < 1e-12
                at_limit += 1
            continue
        tq_t = tq_lo if i == a else tq_hi
        f_err = max(f_err, float(np.abs(f_t - f_l).max()))
        n_err = max(n_err, abs(fn_t - f_l.dot(nrm)))
        # the doubled rolling moment of the dump meets LIGGGHTS' rolling limit (rr reff |F_n|) first
        reff = packing.radius[a] * packing.radius[b] / (packing.radius[a] + packing.radius[b])
        roll_limit = problem.RR_BB * reff * min(k_n * delta, abs(fn_t))
        if ROLLING_IN_DUMP * m_size >= roll_limit * (1 - 1e-6):
            roll_limited += 1
        else:
            t_err = max(t_err, float(np.abs(tq_t - tq_l).max()))
        rows.append((fn_t, f_l.dot(nrm), ft_t, np.linalg.norm(f_l - f_l.dot(nrm) * nrm)))
    torque_scale = max(np.abs(np.array([tdem[k][1] for k in tdem])).max(), 1e-300)

    # ball-wall forces
    walls = read_local_dump(os.path.join(run, "walls.dump"))
    points = packing.wall_points()
    w_ligg = {}
    for row in walls:
        atom = int(row[8]) - 1
        point = row[0:3]
        dist = [abs((point - points[w]).dot(problem.WALL_NORMALS[w])) for w in range(6)]
        w = int(np.argmin(dist))
        w_ligg[(atom, w)] = w_ligg.get((atom, w), 0.0) + row[9:12]
    facet_force = sim.state.facet_force.to_numpy()[:n]
    facet_active = sim.state.facet_active.to_numpy()[:n]
    w_tdem = {(int(a), int(w)): facet_force[a, w] for a, w in zip(*np.nonzero(facet_active == 1))}
    w_common = sorted(set(w_tdem) & set(w_ligg))
    w_only = len(set(w_tdem) ^ set(w_ligg))
    w_err, w_excluded = 0.0, 0
    for key in w_common:
        a, w = key
        f_t, f_l = w_tdem[key], w_ligg[key]
        nrm = problem.WALL_NORMALS[w]
        ft = np.linalg.norm(f_t - f_t.dot(nrm) * nrm)
        delta = packing.radius[a] - (packing.position[a] - points[w]).dot(nrm)
        limit = problem.FRIC_BF * min(problem.kn_ball_facet(packing.radius[a]) * delta, abs(f_t.dot(nrm)))
        approach = -velocity[a].dot(nrm) * DT
        if approach > delta or ft >= limit * (1 - 1e-6):
            w_excluded += 1
            continue
        w_err = max(w_err, float(np.abs(f_t - f_l).max()))
    w_scale = max(np.abs(np.array(list(w_tdem.values()))).max(), 1e-300)
    result = {
        "pairs": len(common), "only_tdem": only_tdem, "only_liggghts": only_ligg, "excluded": excluded, "roll_limited": roll_limited,
        "at_limit": at_limit, "fric_tdem": fric_t, "fric_liggghts": fric_l, "at_tdem": at_t, "at_liggghts": at_l,
        "force_rel": f_err / scale, "normal_rel": n_err / scale, "torque_rel": t_err / torque_scale,
        "walls": len(w_common), "walls_only_one": w_only, "walls_excluded": w_excluded, "wall_rel": w_err / w_scale,
        "rows": np.array(rows),
    }
    worst = max(result["force_rel"], result["torque_rel"], result["wall_rel"])
    result["worst"] = worst
    result["pass"] = bool(worst <= ONE_STEP_TOL and only_tdem == 0 and only_ligg == 0 and w_only == 0)
    return result


# ---------------------------------------------------------------------------------------------
# compression and shear records


def lateral_area(packing: Packing, height: np.ndarray) -> np.ndarray:
    return packing.side * height


def tdem_record(packing: Packing, phases: list[tuple[np.ndarray, int]]) -> np.ndarray:
    """Run tdem through phases of (lid velocity, steps); rows of
    (step, lid height, lid x shift, lid fx, lid fz, floor fz, mean lateral normal force, contacts x 2)."""
    sim = problem.tdem_simulation(packing)
    rows, step = [], 0
    x0 = sim.facet_point(LID)
    for velocity, steps in phases:
        sim.control.set_facet_velocity(LID, np.asarray(velocity, float))
        for _ in range(steps // EVERY):
            sim.step(EVERY)
            step += EVERY
            load = sim.facet_loads()
            lid = sim.facet_point(LID)
            lateral = np.mean([abs(load[w].dot(problem.WALL_NORMALS[w])) for w in range(4)])
            rows.append((step, lid[2], lid[0] - x0[0], load[LID][0], load[LID][2], load[4][2], lateral,
                         2 * sim.contact_count()))
    return np.array(rows)


def liggghts_record(packing: Packing, folder: str, deck: str, variables: dict, phases, procs: int) -> np.ndarray:
    """The same rows from a LIGGGHTS run (lid position from the imposed motion)."""
    problem.run_liggghts(deck, folder, variables, procs)
    data = np.loadtxt(os.path.join(folder, "record.txt"), comments="#")
    steps = data[:, 0]
    keep = (steps > 0) & (steps % EVERY == 0)
    data = data[keep]
    steps = data[:, 0]
    # lid position: integrate the phases' velocities
    z = np.full(len(steps), packing.height)
    x = np.zeros(len(steps))
    start = 0
    for velocity, count in phases:
        inside = np.clip(steps - start, 0, count)
        z += velocity[2] * DT * inside
        x += velocity[0] * DT * inside
        start += count
    lateral = np.mean(np.abs(data[:, 4:8]), axis=1)
    # force the balls exert on the lid: LIGGGHTS reports the force on the mesh, the same thing
    return np.stack([steps, z, x, data[:, 1], data[:, 2], data[:, 3], lateral, data[:, 8]], axis=1)


def compression_phases(packing: Packing):
    speed = STRAIN * packing.height / (LOAD_STEPS * DT)
    return speed, [(np.array([0, 0, -speed]), LOAD_STEPS), (np.array([0, 0, speed]), LOAD_STEPS)]


def compression(packing: Packing, folder: str, procs: int) -> dict:
    speed, phases = compression_phases(packing)
    run = os.path.join(folder, "compression")
    os.makedirs(run, exist_ok=True)
    stored = os.path.join(run, "records.npz")
    if REUSE and os.path.exists(stored):
        d = np.load(stored)
        return {"tdem": d["tdem"], "liggghts": d["liggghts"], "seconds": (0.0, 0.0)}
    prepare_liggghts(packing, run)
    t0 = time.perf_counter()
    ligg = liggghts_record(packing, run, "compression.in", {"dt": DT, "skin": skin_of(packing), "speed": speed,
                                                           "nload": LOAD_STEPS, "every": EVERY}, phases, procs)
    t1 = time.perf_counter()
    tdem = tdem_record(packing, phases)
    t2 = time.perf_counter()
    np.savez(os.path.join(run, "records.npz"), tdem=tdem, liggghts=ligg)
    return {"tdem": tdem, "liggghts": ligg, "seconds": (t2 - t1, t1 - t0)}


def servo_velocity(error: float, integral: float) -> float:
    """The lid's z velocity [m/s] from the stress error e = sigma - target [Pa] and its sum of e dt over
    the shear's steps [Pa s]: u = G (e + I / T_i), clipped to +-SERVO_VMAX (written as shear.in
    writes it, so that both codes round alike). Positive e lifts the lid."""
    u = SERVO_GAIN * (error + integral / SERVO_TI)
    return u - (u - SERVO_VMAX) * (u > SERVO_VMAX) - (u + SERVO_VMAX) * (u < -SERVO_VMAX)


def shear_speed() -> float:
    return SHEAR_DISPLACEMENT / (SHEAR_STEPS * DT)


def tdem_shear_record(packing: Packing, glued: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """tdem through the consolidation and the shear with the servo of servo_velocity updated every step
    on the host. Rows of (step, lid height, lid x shift, lid fx, lid fz, floor fz, mean lateral normal
    force, contacts x 2) every EVERY steps, the lid's force including its glued balls'; and the free
    balls' positions (ids in the packing's order without the glued ones) at the shear's start and end."""
    sim = problem.tdem_simulation(packing, glued=glued)
    area = packing.side**2
    free = int((~glued).sum())
    x0 = sim.facet_point(LID)
    vshear = shear_speed()
    rows, integral, start = [], 0.0, None
    for step in range(1, CONSOLIDATION_STEPS + SHEAR_STEPS + 1):
        sim.step(1)
        load = sim.facet_loads()
        error = load[LID][2] / area - SHEAR_TARGET
        if step > CONSOLIDATION_STEPS:
            integral += error * DT
        sim.control.set_facet_velocity(LID, np.array([vshear if step >= CONSOLIDATION_STEPS else 0.0, 0.0,
                                                      servo_velocity(error, integral)]))
        if step % EVERY == 0:
            lid = sim.facet_point(LID)
            lateral = np.mean([abs(load[w].dot(problem.WALL_NORMALS[w])) for w in range(4)])
            rows.append((step, lid[2], lid[0] - x0[0], load[LID][0], load[LID][2], load[4][2], lateral,
                         2 * sim.contact_count()))
        if step == CONSOLIDATION_STEPS:
            start = sim.state.position.to_numpy()[:free].copy()
    end = sim.state.position.to_numpy()[:free].copy()
    return np.array(rows), np.stack([start, end])


def read_dump_positions(path: str) -> dict[int, np.ndarray]:
    """{timestep: (N, 3) positions by id} of a LIGGGHTS custom dump of id x y z."""
    frames, lines, i = {}, open(path).read().splitlines(), 0
    while i < len(lines):
        if lines[i].startswith("ITEM: TIMESTEP"):
            step = int(lines[i + 1])
            count = int(lines[i + 3])
            rows = np.array([list(map(float, line.split())) for line in lines[i + 9: i + 9 + count]])
            frames[step] = rows[np.argsort(rows[:, 0]), 1:4]
            i += 9 + count
        else:
            i += 1
    return frames


def liggghts_shear_record(packing: Packing, folder: str, procs: int) -> tuple[np.ndarray, np.ndarray]:
    """The same rows and positions from LIGGGHTS (tools/liggghts/shear.in): the lid's position is its
    glued balls' mean position, which fix move carries at the lid's velocity."""
    total = CONSOLIDATION_STEPS + SHEAR_STEPS
    assert total % CONSOLIDATION_STEPS == 0, "positions are dumped every CONSOLIDATION_STEPS steps"
    problem.run_liggghts("shear.in", folder, {
        "dt": DT, "skin": skin_of(packing), "area": packing.side**2, "target": SHEAR_TARGET, "gain": SERVO_GAIN,
        "ti": SERVO_TI, "vmax": SERVO_VMAX, "ncons": CONSOLIDATION_STEPS, "vshear": shear_speed(),
        "nshear": SHEAR_STEPS, "every": EVERY, "dumpevery": CONSOLIDATION_STEPS}, procs)
    data = np.loadtxt(os.path.join(folder, "record.txt"), comments="#")
    data = data[(data[:, 0] > 0) & (data[:, 0] % EVERY == 0)]
    glued = packing.position[problem.glued_mask(packing)]
    z = packing.height + data[:, 10] - glued[:, 2].mean()
    x = data[:, 9] - glued[:, 0].mean()
    lateral = np.mean(np.abs(data[:, 4:8]), axis=1)
    rows = np.stack([data[:, 0], z, x, data[:, 1], data[:, 2], data[:, 3], lateral, data[:, 8]], axis=1)
    frames = read_dump_positions(os.path.join(folder, "positions.dump"))
    return rows, np.stack([frames[CONSOLIDATION_STEPS], frames[total]])


def shear(packing: Packing, folder: str, procs: int) -> dict:
    run = os.path.join(folder, "shear")
    os.makedirs(run, exist_ok=True)
    stored = os.path.join(run, "records.npz")
    if REUSE and os.path.exists(stored):
        d = np.load(stored)
        return {"tdem": d["tdem"], "liggghts": d["liggghts"], "tdem_positions": d["tdem_positions"],
                "liggghts_positions": d["liggghts_positions"], "seconds": (0.0, 0.0)}
    glued = problem.glued_mask(packing)
    top = packing.height * 1.2
    reach = 2.0 * SHEAR_DISPLACEMENT
    problem.write_data(packing, os.path.join(run, "data.lmp"), top=top, glued=glued, reach=reach)
    problem.write_materials(packing, os.path.join(run, "materials.in"), glued=True)
    problem.write_walls(packing, run, top, reach)
    t0 = time.perf_counter()
    ligg, ligg_positions = liggghts_shear_record(packing, run, procs)
    t1 = time.perf_counter()
    tdem, tdem_positions = tdem_shear_record(packing, glued)
    t2 = time.perf_counter()
    np.savez(stored, tdem=tdem, liggghts=ligg, tdem_positions=tdem_positions, liggghts_positions=ligg_positions)
    return {"tdem": tdem, "liggghts": ligg, "tdem_positions": tdem_positions, "liggghts_positions": ligg_positions,
            "seconds": (t2 - t1, t1 - t0)}


# ---------------------------------------------------------------------------------------------
# reports


def report_one_step(results: dict, out: str) -> list[tuple[str, bool]]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    verdicts = []
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    for label, res in results.items():
        ok = res["pass"]
        print(f"one-step {label}: {res['pairs']} ball-ball contacts ({res['excluded']} excluded: active fraction "
              f"or at the Coulomb limit; {res['only_tdem']} only in tdem, {res['only_liggghts']} only in LIGGGHTS), "
              f"{res['walls']} ball-wall ({res['walls_excluded']} excluded, {res['walls_only_one']} in one code only)")
        print(f"  max |dF|/max|F| ball-ball {res['force_rel']:.2e} (normal {res['normal_rel']:.2e}), torque "
              f"{res['torque_rel']:.2e} ({res['roll_limited']} at the rolling limit left out), ball-wall {res['wall_rel']:.2e}; tolerance {ONE_STEP_TOL:.0e}: "
              f"{'PASS' if ok else 'FAIL'}")
        print(f"  {res['at_limit']} ball-ball contacts near a Coulomb limit: {res['at_tdem']} at tdem's (fric kn delta), "
              f"{res['at_liggghts']} at LIGGGHTS' (fric |F_n|); above its own limit at most: tdem "
              f"{res['fric_tdem']:.1e}, LIGGGHTS {res['fric_liggghts']:.1e} of max |F|")
        verdicts.append((f"one-step {label}", ok))
        rows = res["rows"]
        if len(rows):
            axes[0].loglog(rows[:, 0], np.abs(rows[:, 1] - rows[:, 0]) + 1e-30, ".", ms=2, label=label)
            axes[1].loglog(rows[:, 2], np.abs(rows[:, 3] - rows[:, 2]) + 1e-30, ".", ms=2, label=label)
    axes[0].set(xlabel="tdem normal force [N]", ylabel="|LIGGGHTS - tdem| [N]", title="normal force, per contact")
    axes[1].set(xlabel="tdem tangential force [N]", ylabel="|LIGGGHTS - tdem| [N]",
                title="tangential force, per contact")
    for ax in axes:
        ax.legend()
        ax.grid(alpha=0.3)
    fig.suptitle("One step from the same state (differences of 1e-30 N are exact zeros)")
    fig.tight_layout()
    fig.savefig(os.path.join(out, "liggghts-one-step.png"), dpi=110)
    plt.close(fig)
    return verdicts


def stress_columns(packing: Packing, rec: np.ndarray) -> dict:
    area = packing.side**2
    height = rec[:, 1]
    return {"strain": (packing.height - height) / packing.height, "sigma": rec[:, 4] / area,
            "tau": -rec[:, 3] / area,  # the lid moves in +x, the balls resist in -x
            "lateral": rec[:, 6] / lateral_area(packing, height),
            "z": rec[:, 7] / len(packing.radius), "shift": rec[:, 2]}


def suffix(label: str) -> str:
    """Figure name suffix: none for the one-size packing, -mix for the two-size one."""
    return "-mix" if label == "two sizes" else ""


def report_compression(packings: list[Packing], results: list[dict], out: str, label: str, first_seed: int = 1):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 4.2))
    worst = {"sigma": 0.0, "lateral": 0.0, "z": 0.0}
    peaks = {"tdem": [], "liggghts": []}
    for s, (packing, res) in enumerate(zip(packings, results)):
        cols = {code: stress_columns(packing, res[code]) for code in ("tdem", "liggghts")}
        t, lg = cols["tdem"], cols["liggghts"]
        m = min(len(t["sigma"]), len(lg["sigma"]))
        peak = max(t["sigma"].max(), 1e-300)
        lat_peak = max(t["lateral"].max(), 1e-300)
        z_peak = t["z"][int(np.argmax(t["sigma"]))]
        d_sigma = float(np.abs(t["sigma"][:m] - lg["sigma"][:m]).max() / peak)
        d_lat = float(np.abs(t["lateral"][:m] - lg["lateral"][:m]).max() / lat_peak)
        d_z = float(np.abs(t["z"][:m] - lg["z"][:m]).max() / z_peak)
        worst["sigma"] = max(worst["sigma"], d_sigma)
        worst["lateral"] = max(worst["lateral"], d_lat)
        worst["z"] = max(worst["z"], d_z)
        for code in ("tdem", "liggghts"):
            c = cols[code]
            k = int(np.argmax(c["sigma"]))
            peaks[code].append((c["sigma"][k], c["lateral"][k], c["z"][k]))
        sec = res["seconds"]
        print(f"  seed {first_seed + s}: peak sigma tdem {peak:.4g} Pa, LIGGGHTS {lg['sigma'].max():.4g} Pa; max |d|/peak: "
              f"sigma {d_sigma:.2%}, lateral {d_lat:.2%}, Z {d_z:.2%} (tdem {sec[0]:.0f} s, LIGGGHTS {sec[1]:.0f} s)")
        for code, style in (("tdem", "-"), ("liggghts", "--")):
            c = cols[code]
            color = f"C{s}"
            axes[0].plot(c["strain"] * 100, c["sigma"] / 1e3, style, color=color,
                         label=f"{code} seed {first_seed + s}")
            axes[1].plot(c["strain"] * 100, c["lateral"] / 1e3, style, color=color)
            axes[2].plot(c["strain"] * 100, c["z"], style, color=color)
    for code in ("tdem", "liggghts"):
        p = np.array(peaks[code])
        print(f"  {code} over {len(p)} seeds: peak sigma {p[:, 0].mean():.4g} Pa +- {p[:, 0].std(ddof=1) if len(p) > 1 else 0:.3g}"
              f", lateral at peak {p[:, 1].mean():.4g} +- {p[:, 1].std(ddof=1) if len(p) > 1 else 0:.3g} Pa"
              f", Z at peak {p[:, 2].mean():.3f} +- {p[:, 2].std(ddof=1) if len(p) > 1 else 0:.3f}")
    axes[0].set(xlabel="axial strain [%]", ylabel="lid stress [kPa]", title="vertical stress")
    axes[1].set(xlabel="axial strain [%]", ylabel="mean side-wall stress [kPa]", title="lateral stress")
    axes[2].set(xlabel="axial strain [%]", ylabel="coordination number Z", title="coordination number")
    axes[0].legend(fontsize=7)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle(f"Oedometric loading and unloading, {label} (solid: tdem, dashed: LIGGGHTS)")
    fig.tight_layout()
    fig.savefig(os.path.join(out, f"liggghts-compression{suffix(label)}.png"), dpi=110)
    plt.close(fig)
    verdicts = [(f"compression {label} lid stress", worst["sigma"] <= COMPRESSION_TOL),
                (f"compression {label} lateral stress", worst["lateral"] <= COMPRESSION_TOL),
                (f"compression {label} coordination", worst["z"] <= COORDINATION_TOL)]
    print(f"compression {label}: worst seed |d sigma|/peak {worst['sigma']:.2%}, |d lateral|/peak "
          f"{worst['lateral']:.2%} (tolerance {COMPRESSION_TOL:.0%}); |dZ|/Z {worst['z']:.2%} (tolerance "
          f"{COORDINATION_TOL:.0%}): " + ", ".join(f"{'PASS' if ok else 'FAIL'}" for _, ok in verdicts))
    return verdicts


def shear_columns(packing: Packing, rec: np.ndarray) -> dict:
    """The shear's part of a record: lid displacement d [m], tau / sigma on the lid, sigma [Pa] and the
    volumetric strain (h - h0) / h0 (dilation positive; h0 the lid height when the shear starts)."""
    start = rec[rec[:, 0] == CONSOLIDATION_STEPS][0]
    rows = rec[rec[:, 0] > CONSOLIDATION_STEPS]
    return {"d": rows[:, 2], "ratio": -rows[:, 3] / rows[:, 4], "sigma": rows[:, 4] / packing.side**2,
            "volumetric": (rows[:, 1] - start[1]) / start[1]}


def displacement_profile(packing: Packing, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(height of each bin's middle / packing height, the bin's mean x displacement of the free balls over
    the shear / the lid's) in PROFILE_BINS bins of the free balls' centre heights at the shear's start,
    from the floor to the highest of them."""
    start, end = positions
    edges = np.linspace(0.0, start[:, 2].max() * (1 + 1e-12), PROFILE_BINS + 1)
    which = np.clip(np.digitize(start[:, 2], edges) - 1, 0, PROFILE_BINS - 1)
    shift = end[:, 0] - start[:, 0]
    mean = np.array([shift[which == b].mean() if np.any(which == b) else np.nan for b in range(PROFILE_BINS)])
    return 0.5 * (edges[:-1] + edges[1:]) / packing.height, mean / SHEAR_DISPLACEMENT


def report_shear(packings: list[Packing], results: list[dict], out: str, label: str, first_seed: int = 1):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(18, 4.4))
    codes = ("tdem", "liggghts")
    names = {"tdem": "tdem", "liggghts": "LIGGGHTS"}
    curves = {code: {"ratio": [], "volumetric": [], "sigma": [], "profile": []} for code in codes}
    verdicts, hold_ok = [], True
    d = None
    for s, (packing, res) in enumerate(zip(packings, results)):
        line = []
        for code, style in (("tdem", "-"), ("liggghts", "--")):
            c = shear_columns(packing, res[code])
            d = c["d"] if d is None or len(c["d"]) < len(d) else d
            for key in ("ratio", "volumetric", "sigma"):
                curves[code][key].append(c[key])
            height, profile = displacement_profile(packing, res[f"{code}_positions"])
            curves[code]["profile"].append(profile)
            k = int(np.argmax(c["ratio"]))
            hold = float(np.sqrt(np.mean((c["sigma"] / SHEAR_TARGET - 1.0) ** 2)))
            worst = float(np.abs(c["sigma"] / SHEAR_TARGET - 1.0).max())
            hold_ok &= hold <= SERVO_HOLD
            line.append(f"{names[code]} peak tau/sigma {c['ratio'][k]:.3f} at {c['d'][k] * 1e3:.2f} mm, "
                        f"{c['ratio'][-1]:.3f} at the end, volumetric strain at the end {c['volumetric'][-1]:.2%}, "
                        f"sigma off the target rms {hold:.2%} (at most {worst:.1%})")
            color = f"C{s}"
            axes[0].plot(c["d"] * 1e3, c["ratio"], style, color=color, lw=0.8,
                         label=f"{names[code]} seed {first_seed + s}")
            axes[1].plot(c["d"] * 1e3, c["volumetric"] * 100, style, color=color, lw=0.8)
            axes[2].plot(c["d"] * 1e3, c["sigma"] / 1e3, style, color=color, lw=0.8)
            axes[3].plot(profile, height, style, color=color, lw=0.8, marker=".")
        t, lg = (shear_columns(packing, res[code]) for code in codes)
        n = min(len(t["d"]), len(lg["d"]))
        upto = int(np.argmax(t["ratio"])) + 1  # up to tdem's peak, before the trajectories part
        line.append(f"up to the peak the codes differ by at most {np.abs(t['ratio'][:upto] - lg['ratio'][:upto]).max():.2g} "
                    f"in tau/sigma, {np.abs(t['volumetric'][:upto] - lg['volumetric'][:upto]).max():.2g} in volumetric "
                    f"strain; over the record {np.abs(t['ratio'][:n] - lg['ratio'][:n]).max():.2g}, "
                    f"{np.abs(t['volumetric'][:n] - lg['volumetric'][:n]).max():.2g}")
        sec = res["seconds"]
        print(f"  seed {first_seed + s}: " + "; ".join(line) + f" (tdem {sec[0]:.0f} s, LIGGGHTS {sec[1]:.0f} s)")
    m = len(d)
    for key, name in (("ratio", "stress ratio"), ("volumetric", "volumetric strain")):
        arr = {code: np.array([a[:m] for a in curves[code][key]]) for code in codes}
        mean = {code: arr[code].mean(axis=0) for code in codes}
        spread = {code: arr[code].std(axis=0, ddof=1) if len(arr[code]) > 1 else np.zeros(m) for code in codes}
        diff_rms = float(np.sqrt(np.mean((mean["tdem"] - mean["liggghts"]) ** 2)))
        spread_rms = float(np.sqrt(np.mean(np.maximum(spread["tdem"], spread["liggghts"]) ** 2)))
        ok = diff_rms <= SHEAR_TOL * spread_rms
        verdicts.append((f"shear {label} {name}", ok))
        peaks = {code: arr[code].max(axis=1) for code in codes}
        print(f"shear {label} {name}: rms |mean tdem - mean LIGGGHTS| {diff_rms:.3g}, rms spread over seeds "
              f"{spread_rms:.3g} (tdem {np.sqrt(np.mean(spread['tdem'] ** 2)):.3g}, LIGGGHTS "
              f"{np.sqrt(np.mean(spread['liggghts'] ** 2)):.3g}); tolerance: {SHEAR_TOL:g} x the spread: "
              f"{'PASS' if ok else 'FAIL'}")
        sd = {code: arr[code][:, -1].std(ddof=1) if len(arr[code]) > 1 else 0.0 for code in codes}
        psd = {code: peaks[code].std(ddof=1) if len(peaks[code]) > 1 else 0.0 for code in codes}
        print(f"  peak: tdem {peaks['tdem'].mean():.4g} +- {psd['tdem']:.2g}, LIGGGHTS {peaks['liggghts'].mean():.4g} "
              f"+- {psd['liggghts']:.2g}; at the end: tdem {mean['tdem'][-1]:.4g} +- {sd['tdem']:.2g}, LIGGGHTS "
              f"{mean['liggghts'][-1]:.4g} +- {sd['liggghts']:.2g}")
        scale = 100 if key == "volumetric" else 1
        for code, style in (("tdem", "-"), ("liggghts", "--")):
            axes[0 if key == "ratio" else 1].plot(d * 1e3, mean[code] * scale, style, color="k", lw=2,
                                                 label=f"{names[code]} mean" if key == "ratio" else None)
    verdicts.append((f"shear {label} servo", hold_ok))
    print(f"shear {label} servo: every run's rms |sigma / target - 1| over the shear within {SERVO_HOLD:.0%}: "
          f"{'PASS' if hold_ok else 'FAIL'}")
    for code, style in (("tdem", "-"), ("liggghts", "--")):
        profile = np.nanmean(np.array(curves[code]["profile"]), axis=0)
        axes[3].plot(profile, height, style, color="k", lw=2, label=f"{names[code]} mean")
        print(f"  {names[code]} displacement profile (x shift / lid's, by height from the floor up, mean over seeds): "
              + " ".join(f"{v:.2f}" for v in profile))
    axes[0].set(xlabel="lid displacement [mm]", ylabel="tau / sigma on the lid", title="stress ratio")
    axes[1].set(xlabel="lid displacement [mm]", ylabel="(h - h0) / h0 [%]", title="volumetric strain (dilation +)")
    axes[2].set(xlabel="lid displacement [mm]", ylabel="lid stress [kPa]",
                title=f"vertical stress (servo target {SHEAR_TARGET / 1e3:g} kPa)")
    axes[3].set(xlabel="ball x displacement / lid's", ylabel="height at the shear's start / H",
                title="displacement profile (free balls)")
    axes[0].legend(fontsize=7)
    axes[3].legend(fontsize=7)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.suptitle(f"Shear by a lid with a glued layer under a constant vertical stress, {label} "
                 "(solid: tdem, dashed: LIGGGHTS, thick: means over the seeds)")
    fig.tight_layout()
    fig.savefig(os.path.join(out, f"liggghts-shear{suffix(label)}.png"), dpi=110)
    plt.close(fig)
    return verdicts


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=2000, help="balls in the packing")
    parser.add_argument("--seed", type=int, default=1, help="first seed")
    parser.add_argument("--seeds", type=int, default=3, help="seeds of the compression and shear cases")
    parser.add_argument("--mix", action="store_true", help="compression and shear on the two-size mix")
    parser.add_argument("--case", default="all", choices=("one-step", "compression", "shear", "all"),
                        help="one-step: every contact's force after one step from the same state; compression: "
                             "oedometric loading by the lid and unloading; shear: the lid, its glued layer below "
                             f"it, moves {SHEAR_DISPLACEMENT * 1e3:g} mm sideways under a servo holding "
                             f"{SHEAR_TARGET / 1e3:g} kPa; all: the three (default)")
    parser.add_argument("--out", default="runs/liggghts-validation",
                        help="folder for runs and figures (runs/ is ignored by git)")
    parser.add_argument("--procs", type=int, default=1, help="LIGGGHTS MPI processes (mpirun -np)")
    parser.add_argument("--reuse", action="store_true",
                        help="report from the runs' stored records.npz where present (figures, numbers) instead of "
                             "running them again")
    args = parser.parse_args(argv)
    global REUSE
    REUSE = args.reuse

    if problem.liggghts_binary() is None:
        print("LIGGGHTS is not installed (apt-get install liggghts openmpi-bin): nothing to compare")
        print("0/0 comparisons within tolerance")
        return 2
    from tdem.solver import runtime

    runtime.init("cpu")
    os.makedirs(args.out, exist_ok=True)
    verdicts = []
    label = "two sizes" if args.mix else "one size"
    if args.case in ("one-step", "all"):
        results = {}
        for mix in (False, True):
            packing, folder = packing_for(args.n, args.seed, mix, args.out)
            results["two sizes" if mix else "one size"] = one_step(packing, folder, args.seed, args.procs)
        verdicts += report_one_step(results, args.out)
    for case, run, report in (("compression", compression, report_compression), ("shear", shear, report_shear)):
        if args.case not in (case, "all"):
            continue
        packings, results = [], []
        for seed in range(args.seed, args.seed + args.seeds):
            packing, folder = packing_for(args.n, seed, args.mix, args.out)
            packings.append(packing)
            results.append(run(packing, folder, args.procs))
        verdicts += report(packings, results, args.out, label, args.seed)
    passed = sum(ok for _, ok in verdicts)
    print(f"{passed}/{len(verdicts)} comparisons within tolerance")
    return 0 if passed == len(verdicts) else 1


if __name__ == "__main__":
    sys.exit(main())
