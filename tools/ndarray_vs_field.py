"""The contact loop's shape over Taichi ndarrays and over Taichi fields: device time of each.

The solver's kernels take ndarrays (they compile once per process whatever the
scene size, and run in compute graphs); kernels over fields see fixed
addresses, but a kernel specialised on a set of fields compiles again for
every new set. This measures what the ndarrays cost inside a kernel: one
loop of the step's shape (each of N balls visits 3 listed partners, reads
their position, velocity, spin and radius, evaluates a linear spring with a
capped shear spring, writes four vectors and a flag to the slot and sums the
reactions), the same code over packed ndarrays laid out as tdem's
(quantity-major particles, slot-major slots) and over fields of the same
layout, launches alternated, timed by Taichi's kernel profiler (device time,
no launch overhead). The last line: ``fields/ndarrays: <ratio> ...``.

    python tools/ndarray_vs_field.py [--n 14000] [--launches 300] [--rounds 3]
"""

# No `from __future__ import annotations`: Taichi reads kernel annotations as objects.

import argparse

import numpy as np
import taichi as ti

PARTNERS = 3  # listed partners a ball (tdem's beds: 3.1 on average)
NEIGHBOUR_SPAN = 60  # partners among the next this many ball indices (generation leaves neighbours close)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=14000, help="balls")
    parser.add_argument("--launches", type=int, default=300, help="launches of each kernel a round")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    ti.init(arch=ti.cpu, default_fp=ti.f64, log_level=ti.WARN, kernel_profiler=True)
    from taichi.lang import impl

    n, per = args.n, PARTNERS
    vec3 = ti.math.vec3
    rng = np.random.default_rng(0)
    start = (np.arange(n) * per).astype(np.int32)
    partner = np.clip(np.arange(n)[:, None] + rng.integers(1, NEIGHBOUR_SPAN, (n, per)), 0, n - 1)
    partner = partner.astype(np.int32).ravel()
    slots = n * per
    position = rng.random((n, 3)) * 0.05
    particles = np.stack([position, 0.1 * position, 0.2 * position])
    scalars = np.stack([np.full(n, 1e-3), np.full(n, 1e-5)])
    slot_ints = np.stack([partner, np.ones(slots, np.int32)], 1)

    def arrays(vector, scalar):
        """The same six arrays as ndarrays (ti.Vector.ndarray, ti.ndarray) or fields (ti.Vector.field, ti.field)."""
        return (vector(3, ti.f64, (3, n)), scalar(ti.f64, (2, n)), scalar(ti.i32, n), scalar(ti.i32, (slots, 2)),
                vector(3, ti.f64, (slots, 4)), vector(3, ti.f64, (n, 2)))

    pv, ps, st, si, sv, out = arrays(ti.Vector.ndarray, ti.ndarray)
    fpv, fps, fst, fsi, fsv, fout = arrays(ti.Vector.field, ti.field)
    for nd, fd, values in ((pv, fpv, particles), (ps, fps, scalars), (st, fst, start), (si, fsi, slot_ints)):
        nd.from_numpy(values)
        fd.from_numpy(values)
    sv.fill(0.0)

    @ti.func
    def law(xi, vi, wi, xj, vj, wj, ri, rj, shear, roll):
        branch = xj - xi
        distance = branch.norm()
        normal = branch / distance
        rel_velocity = vj - vi + wj.cross(normal * rj) - wi.cross(normal * ri)
        normal_speed = rel_velocity.dot(normal)
        spring = shear - (rel_velocity - normal_speed * normal) * 1e-2
        if spring.norm_sqr() > 1.0:
            spring *= 1.0 / spring.norm()
        moment = roll - (wj - wi) * 1e-6
        force = (1e4 * (ri + rj - distance) - 0.1 * normal_speed) * normal + spring
        return force, spring, moment, normal.cross(force) * ri

    V2 = ti.types.ndarray(dtype=vec3, ndim=2)
    F2 = ti.types.ndarray(dtype=ti.f64, ndim=2)
    I1 = ti.types.ndarray(dtype=ti.i32, ndim=1)
    I2 = ti.types.ndarray(dtype=ti.i32, ndim=2)

    @ti.func
    def ball(i, pv: ti.template(), ps: ti.template(), st: ti.template(), si: ti.template(), sv: ti.template(),
             out: ti.template(), per):
        """Ball i's listed partners: the one body both kernels run (ndarrays or fields, as passed)."""
        xi, vi, wi, ri = pv[0, i], pv[1, i], pv[2, i], ps[0, i]
        total_force, total_torque = vec3(0.0), vec3(0.0)
        for k in range(st[i], st[i] + per):
            j = si[k, 0]
            f, s, r, t = law(xi, vi, wi, pv[0, j], pv[1, j], pv[2, j], ri, ps[0, j], sv[k, 0], sv[k, 1])
            sv[k, 0], sv[k, 1], sv[k, 2], sv[k, 3] = s, r, f, t
            si[k, 1] = 1
            total_force -= f
            total_torque -= t
        out[i, 0], out[i, 1] = total_force, total_torque

    @ti.kernel
    def over_ndarrays(pv: V2, ps: F2, st: I1, si: I2, sv: V2, out: V2, n: ti.i32, per: ti.i32):
        for i in range(n):
            ball(i, pv, ps, st, si, sv, out, per)

    @ti.kernel
    def over_fields(n: ti.i32, per: ti.i32):
        for i in range(n):
            ball(i, fpv, fps, fst, fsi, fsv, fout, per)

    over_ndarrays(pv, ps, st, si, sv, out, n, per)  # compile both
    over_fields(n, per)
    ratios = []
    for _ in range(args.rounds):
        ti.profiler.clear_kernel_profiler_info()
        for _ in range(args.launches):
            over_ndarrays(pv, ps, st, si, sv, out, n, per)
            over_fields(n, per)
        ti.sync()
        records = impl.get_runtime().prog.get_kernel_profiler_records()
        times = {name: np.array([r.kernel_time for r in records if r.name.startswith(name) and "range_for" in r.name])
                 for name in ("over_ndarrays", "over_fields")}
        nd_t, f_t = times["over_ndarrays"], times["over_fields"]
        ratios.append(float(np.median(f_t) / np.median(nd_t)))
        print(f"device time of the loop, ms, best / median of {args.launches}: ndarrays {nd_t.min():.3f} / "
              f"{np.median(nd_t):.3f}, fields {f_t.min():.3f} / {np.median(f_t):.3f}")
    print(f"fields/ndarrays: {np.median(ratios):.2f} (median device time, median of {args.rounds} rounds; "
          f"{n} balls, {n * per} slots)")


if __name__ == "__main__":
    main()
