"""The figures of ``tdem report`` (matplotlib, Agg, headless), drawn from results.h5 only.

Every figure is a fixed size (``SIZES``, inches at ``DPI``) so that reports of
different runs line up. Strains are plotted in percent, stresses in kPa,
angles in degrees; the paper's reference values are drawn in grey where they
apply (monotonic drained runs).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from tdem.results import analysis, layers, ring_forces
from tdem.results.summary import PAPER, PLATEAU_FRACTION, SNAPSHOT_MATCH, RunData, shear_curve

DPI = 150
SIZES = {  # [in]; at DPI 150 e.g. stress_strain.png is 1200 x 1050 px
    "stress_strain": (8.0, 7.0), "principal": (8.0, 5.0), "rotation": (8.0, 5.0), "roses": (12.0, 6.5),
    "profile": (7.0, 6.0), "slice": (10.0, 7.0), "path": (11.0, 5.0), "ring_forces": (8.0, 7.0),
    "uniformity": (11.0, 5.0),
}
SLAB_HALF_WIDTH = 0.002  # [m] the paper's Fig. 11 slab, y = -2 to 2 mm
PAPER_COLOR = "0.45"


def _figure(name: str, **kw) -> Figure:
    return Figure(figsize=SIZES[name], dpi=DPI, layout="constrained", **kw)


def _save(fig: Figure, out: Path, name: str) -> Path:
    path = out / f"{name}.png"
    fig.savefig(path, dpi=DPI)
    return path


def _pct(x):
    return 100.0 * np.asarray(x, dtype=np.float64)


def draw_all(run: RunData, summary: dict, out: Path, at) -> tuple[list[Path], list[str]]:
    """Every figure that the run's data allow; notes say which could not be drawn and why."""
    written, notes = [], []
    curve = shear_curve(run)
    for name, draw in (("stress_strain", _stress_strain), ("principal", _principal), ("rotation", _rotation)):
        if curve is None:
            notes.append(f"{name}.png not drawn: no shear records")
            continue
        written.append(draw(run, curve, summary, out))
    if curve is not None and (run.shear_config or {}).get("path", "monotonic") not in ("monotonic", "cyclic"):
        written.append(_path(curve, out))
    states = _chosen_snapshots(run, at)
    if not states:
        notes.append("roses.png, profile.png and slice.png not drawn: no snapshots")
    else:
        written.append(_roses(run, states, out))
        written.append(_slice(run, states, out))
        sheared = [s for s in states if s[1].stage == "shear"]
        if sheared:
            written.append(_profile(run, sheared, out))
        else:
            notes.append("profile.png not drawn: no snapshot in the shear stage yet")
        wanted = [g for g in at if not any(s[1].shear_strain is not None and abs(s[1].shear_strain - g)
                                           <= SNAPSHOT_MATCH for s in states)]
        if wanted:
            notes.append("no snapshot near shear strain " + ", ".join(f"{100 * g:g} %" for g in wanted)
                         + " for roses and profiles (set output.snapshot_at_strain to get them)")
    return written, notes


# ----------------------------------------------------------------------------- series figures



def _stress_strain(run: RunData, curve, summary, out: Path) -> Path:
    fig = _figure("stress_strain")
    top, bottom = fig.subplots(2, 1, sharex=True)
    g = _pct(curve["shear_strain"])
    top.plot(g, curve["stress_ratio"], "-o", ms=3, color="C0", label="tdem")
    if summary["peak_stress_ratio"] is not None:
        top.plot(100 * summary["peak_strain"], summary["peak_stress_ratio"], "*", ms=14, color="C3",
                 label=f"peak {summary['peak_stress_ratio']:.3f} at {100 * summary['peak_strain']:.1f} %")
    bottom.plot(g, _pct(curve["volumetric_strain"]), "-o", ms=3, color="C0", label="tdem")
    bottom.axhline(0.0, color="k", lw=0.6)
    if summary["dilation_onset_strain"] is not None:
        onset = summary["dilation_onset_strain"]
        bottom.plot(100 * onset, 100 * summary["max_contraction"], "v", ms=10, color="C3",
                    label=f"contraction to dilation at {100 * onset:.1f} %")
        top.axvline(100 * onset, color="C3", lw=0.8, ls=":")
    if summary["contraction_plateau"] is not None:
        first, last = summary["contraction_plateau"]
        last = summary["final_shear_strain"] if last is None else last
        bottom.axvspan(100 * first, 100 * last, color="C3", alpha=0.12, lw=0,
                       label=f"eps_v within {100 * PLATEAU_FRACTION:g} % of its maximum")
    if run.is_paper_case:
        p = PAPER["peak_stress_ratio"]
        top.axhline(p["dem"], color=PAPER_COLOR, ls="--", lw=1, label=f"paper peak, DEM {p['dem']}")
        top.axhline(p["test"], color=PAPER_COLOR, ls=":", lw=1, label=f"paper peak, test {p['test']}")
        d = PAPER["dilation_onset_strain"]
        bottom.axvline(100 * d["dem"], color=PAPER_COLOR, ls="--", lw=1,
                       label=f"paper contraction to dilation, DEM {100 * d['dem']:.0f} %")
        bottom.axvline(100 * d["test"], color=PAPER_COLOR, ls=":", lw=1,
                       label=f"paper contraction to dilation, test {100 * d['test']:.0f} %")
    top.set_ylabel("stress ratio tau / sigma_v [-]")
    top.set_title("(a) stress ratio")
    bottom.set_ylabel("volumetric strain eps_v [%] (contraction +)")
    bottom.set_xlabel("shear strain gamma [%]")
    bottom.set_title("(b) volumetric strain")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    top.set_xlim(left=0.0)
    fig.suptitle(f"{run.path.parent.name}: stress-strain (cf. paper Fig. 10)")
    return _save(fig, out, "stress_strain")


def _principal_stresses(curve) -> np.ndarray:
    """(n, 3) sigma_1..3 [Pa]: the series' columns, else from the mean measurement-sphere tensor."""
    if all(f"sigma_{k}" in curve for k in (1, 2, 3)):
        return np.column_stack([curve[f"sigma_{k}"] for k in (1, 2, 3)])
    return analysis.principal_stresses(np.asarray(curve["measure_stress"]).mean(axis=1)).values


def _principal(run: RunData, curve, summary, out: Path) -> Path:
    fig = _figure("principal")
    ax = fig.subplots()
    g = _pct(curve["shear_strain"])
    sigma = _principal_stresses(curve) / 1e3
    for k, style in enumerate(("-o", "-s", "-^")):
        ax.plot(g, sigma[:, k], style, ms=3, label=f"sigma_{k + 1}")
    if "vertical_stress" in curve:
        ax.plot(g, curve["vertical_stress"] / 1e3, color="k", lw=0.8, ls="--", label="sigma_v (top cap)")
    ax.set_xlabel("shear strain gamma [%]")
    ax.set_ylabel("principal stress [kPa] (compression +)")
    ax.set_title(f"{run.path.parent.name}: principal stresses, mean of the measurement spheres (cf. paper Fig. 14)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_xlim(left=0.0)
    return _save(fig, out, "principal")


def _rotation(run: RunData, curve, summary, out: Path) -> Path:
    fig = _figure("rotation")
    ax = fig.subplots()
    g = _pct(curve["shear_strain"])
    psi, xi = curve["psi_deg"], curve["xi_deg"]
    ax.plot(g, psi, "-o", ms=3, color="C0", label="psi (major principal stress)")
    ax.plot(g, xi, "-s", ms=3, color="C1", label="xi (major principal strain increment)")
    ax.plot(g, psi - xi, "-^", ms=3, color="C2", label="psi - xi (non-coaxiality)")
    if "xi_boundary_deg" in curve:
        ax.plot(g, curve["xi_boundary_deg"], lw=0.8, color="C1", alpha=0.5, label="xi from the caps")
    if run.is_paper_case:
        end = float(np.nanmax(g))
        ax.hlines(PAPER["psi_deg_plateau"], 100 * PAPER["psi_plateau_from_strain"], end, color=PAPER_COLOR,
                  ls="--", lw=1, label="paper psi ~35 deg past 15 %")
        ax.fill_between([0.0, end], *PAPER["xi_deg"], color=PAPER_COLOR, alpha=0.2, lw=0,
                        label="paper xi 43-45 deg")
    ax.axhline(0.0, color="k", lw=0.6)
    ax.set_xlabel("shear strain gamma [%]")
    ax.set_ylabel("angle from the vertical [deg]")
    ax.set_title(f"{run.path.parent.name}: principal stress and strain-increment rotation (cf. paper Fig. 15)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_xlim(left=0.0)
    return _save(fig, out, "rotation")


def _path(curve, out: Path) -> Path:
    fig = _figure("path")
    left, right = fig.subplots(1, 2)
    left.plot(_pct(curve["shear_strain_x"]), _pct(curve["shear_strain_y"]), "-", color="C0")
    left.set_xlabel("shear strain gamma_x [%]")
    left.set_ylabel("shear strain gamma_y [%]")
    left.set_title("strain path")
    right.plot(curve["shear_stress_x"] / 1e3, curve["shear_stress_y"] / 1e3, "-", color="C3")
    right.set_xlabel("shear stress tau_x [kPa]")
    right.set_ylabel("shear stress tau_y [kPa]")
    right.set_title("stress path")
    for ax in (left, right):
        ax.set_aspect("equal", adjustable="datalim")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.axvline(0.0, color="k", lw=0.5)
        ax.grid(alpha=0.3)
    return _save(fig, out, "path")


# ----------------------------------------------------------------------------- snapshot figures


def _chosen_snapshots(run: RunData, at) -> list[tuple[str, object]]:
    """(label, SnapshotInfo): the state after consolidation, then the snapshot nearest each chosen strain.

    Falls back to the last shear snapshot when none is within SNAPSHOT_MATCH of a chosen strain.
    """
    states = []
    consolidated = [s for s in run.snapshots if s.stage == "consolidate"]
    if consolidated:
        states.append(("after consolidation", consolidated[-1]))
    sheared = [s for s in run.snapshots if s.stage == "shear" and s.shear_strain is not None]
    used = set()
    for g in at:
        if not sheared:
            break
        best = min(sheared, key=lambda s: abs(s.shear_strain - g))
        if abs(best.shear_strain - g) <= SNAPSHOT_MATCH and best.step not in used:
            used.add(best.step)
            states.append((f"gamma = {100 * best.shear_strain:.1f} %", best))
    if sheared and not used:
        last = sheared[-1]
        states.append((f"gamma = {100 * last.shear_strain:.1f} % (last snapshot)", last))
    if not states and run.snapshots:
        last = run.snapshots[-1]
        states.append((f"{last.stage} end, step {last.step}", last))
    return states


def _contacts(snap: dict, direction_rad: float):
    """Ball-ball contact normals and normal-force magnitudes [N] of a snapshot."""
    force = snap.get("contact_force", np.zeros((0, 3))).reshape(-1, 3)
    normal = snap.get("contact_normal", np.zeros((0, 3))).reshape(-1, 3)
    return normal, np.abs(np.einsum("ij,ij->i", force, normal))


def _roses(run: RunData, states, out: Path) -> Path:
    fig = _figure("roses")
    columns = len(states)
    axes = fig.subplots(2, columns, subplot_kw={"projection": "polar"}, squeeze=False)
    for c, (label, info) in enumerate(states):
        snap = run.snapshot(info.step)
        normal, fn = _contacts(snap, run.shear_direction_rad)
        rose = analysis.rose_diagram(normal, fn, direction_rad=run.shear_direction_rad)
        width = np.radians(rose.bin_deg[1] - rose.bin_deg[0]) if len(rose.bin_deg) > 1 else np.pi
        theta = np.radians(np.concatenate([rose.bin_deg, rose.bin_deg + 180.0]))
        principal = analysis.rose_principal_deg(rose)
        for r, (values, what, color) in enumerate(((rose.mean_force, "mean normal force [N]", "C3"),
                                                   (100 * rose.density, "contact normals [% per bin]", "C0"))):
            ax = axes[r, c]
            ax.bar(theta, np.concatenate([values, values]), width=width, color=color, alpha=0.75,
                   edgecolor="k", lw=0.3)
            ax.set_thetagrids(range(0, 360, 45), fontsize=7)
            ax.tick_params(axis="y", labelsize=7)
            title = f"{label}\n{what}" if r == 0 else what
            if r == 0 and np.isfinite(principal):
                top = float(values.max()) if values.size else 1.0
                ax.plot(np.radians([principal, principal + 180.0]), [top, top], "k--", lw=1)
                title += f"\nprincipal direction {principal:.0f} deg"
            ax.set_title(title, fontsize=8)
    text = "x-z plane of the shear direction, 10-deg bins, 90 deg = vertical, 0 deg = shear direction"
    if run.is_paper_case:
        text += "; paper Fig. 12: mean force near 90 deg after consolidation, 45 deg at 40 %"
    fig.suptitle(f"{run.path.parent.name}: contact rose diagrams\n{text}", fontsize=9)
    return _save(fig, out, "roses")


def _in_shear_frame(points: np.ndarray, direction_rad: float) -> np.ndarray:
    """(n, 3) points with x along the shear direction, y across it (rotation about z)."""
    return np.asarray(points, np.float64).reshape(-1, 3) @ analysis.rotation_to_shear_frame(direction_rad).T


def _profile(run: RunData, states, out: Path) -> Path:
    fig = _figure("profile")
    ax = fig.subplots()
    for k, (label, info) in enumerate(states):
        snap = run.snapshot(info.step)
        attrs = snap["attrs"]
        z_bottom = float(np.asarray(attrs.get("cap_bottom_position", [0, 0, 0]))[2])
        z_top = float(attrs.get("cap_top_z", snap["position"][:, 2].max()))
        layer = float(attrs.get("ring_height", (z_top - z_bottom) / 10))
        displacement = snap.get("displacement")
        if displacement is None:
            displacement = np.zeros_like(snap["position"])
        direction = analysis.rotation_to_shear_frame(run.shear_direction_rad)[0, :2]
        height = z_top - z_bottom
        cap = info.shear_strain * height if info.shear_strain is not None else np.nan
        color = f"C{k % 10}"
        if "cell_width" in attrs:
            # A periodic cell: its series' profile, from unwrapped positions (a snapshot holds wrapped ones),
            # in the cell's frame: the bottom images still, the top ones moved by -gamma H.
            row = np.flatnonzero(np.asarray(run.series["step"]) == info.step)
            profile = np.asarray(run.series["layer_displacement"][row[-1]]) if len(row) else np.full((10, 2), np.nan)
            z, u = (np.arange(len(profile)) + 0.5) * height / len(profile), profile @ direction
            uniform = ([0.0, -1e3 * cap], [0.0, 1e3 * height])
        else:
            count = max(1, int(round((z_top - z_bottom) / layer)))
            mean_u, mean_z, _ = layers.layer_means(snap["position"], snap["radius"], displacement, z_bottom, z_top,
                                                   count)
            z, u = mean_z - z_bottom, mean_u @ direction
            uniform = ([1e3 * cap, 0.0], [0.0, 1e3 * height])
        ax.plot(1e3 * u, 1e3 * z, "-o", ms=4, color=color, label=label)
        ax.plot(*uniform, ls="--", lw=0.8, color=color)
    ax.plot([], [], ls="--", color="k", lw=0.8, label="uniform shear (straight line)")
    ax.set_xlabel("displacement along the shear direction since shear began [mm]")
    ax.set_ylabel("height above the bottom cap [mm]")
    ax.set_title(f"{run.path.parent.name}: displacement profile, mean per layer (cf. paper Fig. 13)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, out, "profile")


def _slice(run: RunData, states, out: Path) -> Path:
    chosen = [states[0]] + ([states[-1]] if len(states) > 1 else [])
    fig = _figure("slice")
    axes = fig.subplots(len(chosen), 1, squeeze=False)[:, 0]
    snaps = [run.snapshot(info.step) for _, info in chosen]
    forces = [_contacts(s, run.shear_direction_rad)[1] for s in snaps]
    top_force = max([float(f.max()) for f in forces if f.size] or [1.0])
    import matplotlib.cm as cm
    import matplotlib.colors as mcolors

    norm = mcolors.Normalize(0.0, top_force)
    for ax, (label, info), snap, fn in zip(axes, chosen, snaps, forces):
        pairs = snap.get("contact_pairs", np.zeros((0, 2), np.int64)).reshape(-1, 2).astype(np.int64)
        points, ends = snap["position"], snap["position"][pairs[:, 1]]
        if "cell_width" in snap["attrs"]:  # a periodic cell, centred; a partner may be an image across a boundary
            centre = np.array([0.5 * float(snap["attrs"]["cell_width"])] * 2 + [0.0])
            points = points - centre
            ends = 2.0 * (snap["contact_point"] - centre) - points[pairs[:, 0]]
        position = _in_shear_frame(points, run.shear_direction_rad)
        a, b = position[pairs[:, 0]], _in_shear_frame(ends, run.shear_direction_rad)
        keep = np.abs(0.5 * (a[:, 1] + b[:, 1])) <= SLAB_HALF_WIDTH
        segments = 1e3 * np.stack([a[keep][:, [0, 2]], b[keep][:, [0, 2]]], axis=1)
        f = fn[keep]
        mean = float(f.mean()) if f.size and f.mean() > 0 else 1.0
        ax.add_collection(LineCollection(segments, linewidths=np.clip(1.5 * f / mean, 0.2, 6.0),
                                         colors=cm.viridis(norm(f)), capstyle="round"))
        attrs = snap["attrs"]
        radius = float(attrs.get("specimen_radius", np.abs(position[:, 0]).max()))
        z_top = float(attrs.get("cap_top_z", position[:, 2].max()))
        z_bottom = float(np.asarray(attrs.get("cap_bottom_position", [0, 0, 0]))[2])
        ax.hlines(1e3 * np.array([z_bottom, z_top]), -1e3 * radius * 1.1, 1e3 * radius * 1.1, color="0.3", lw=2)
        rings = snap.get("ring_position")
        if rings is not None and len(rings) and "ring_height" in attrs:
            rings = _in_shear_frame(rings.reshape(-1, 3), run.shear_direction_rad)
            half = 0.5 * float(attrs["ring_height"])
            inner = float(attrs.get("ring_inner_radius", radius))
            for side in (-1.0, 1.0):
                x = 1e3 * (rings[:, 0] + side * inner)
                ax.vlines(x, 1e3 * (rings[:, 2] - half), 1e3 * (rings[:, 2] + half), color="0.5", lw=1.5)
        ax.set_xlim(-1.15e3 * radius, 1.15e3 * radius)
        ax.set_ylim(1e3 * z_bottom - 1.0, 1e3 * z_top + 1.0)
        ax.set_aspect("equal")
        ax.set_xlabel("x along the shear direction [mm]")
        ax.set_ylabel("z [mm]")
        ax.set_title(f"{label}: {int(keep.sum())} contacts in |y| <= {1e3 * SLAB_HALF_WIDTH:g} mm", fontsize=9)
    fig.colorbar(cm.ScalarMappable(norm=norm, cmap="viridis"), ax=list(axes), label="normal force [N]",
                 shrink=0.8)
    fig.suptitle(f"{run.path.parent.name}: force network in a slab along the shear direction "
                 "(line width ~ force; cf. paper Fig. 11)", fontsize=10)
    return _save(fig, out, "slice")


# ----------------------------------------------------------------------------- --compare


def _label_panels(fig, top, bottom, top_label: str, bottom_label: str, title: str) -> None:
    """Two panels over shear strain, runs compared: a zero line below, labels, grids, legends."""
    bottom.axhline(0.0, color="k", lw=0.6)
    top.set_ylabel(top_label)
    bottom.set_ylabel(bottom_label)
    bottom.set_xlabel("shear strain gamma [%]")
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    top.set_xlim(left=0.0)
    fig.suptitle(title)


def draw_compare(runs: list[RunData], labels: list[str], out: Path, reference=None) -> tuple[list[Path], list[str]]:
    """stress_strain.png, principal.png, rotation.png and, for apparatus runs (their /series/ring_force),
    ring_forces.png, with one curve per run.

    reference: (label, {"shear_strain", "stress_ratio", "volumetric_strain": arrays}) drawn as
    black points under the runs' stress-strain curves (a lab curve); columns it lacks are left out.
    """
    notes = []
    curves = []
    for run, label in zip(runs, labels):
        curve = shear_curve(run)
        if curve is None:
            notes.append(f"{label}: no shear records, left out of the figures")
        curves.append(curve)
    paper = any(r.is_paper_case for r in runs)
    written = []
    fig = _figure("stress_strain")
    top, bottom = fig.subplots(2, 1, sharex=True)
    if reference is not None:
        name, ref = reference
        g = _pct(np.asarray(ref["shear_strain"]))
        style = dict(color="k", marker="o", ms=2.5, ls="none", label=name, zorder=1)
        if "stress_ratio" in ref:
            top.plot(g, ref["stress_ratio"], **style)
        if "volumetric_strain" in ref:
            bottom.plot(g, _pct(np.asarray(ref["volumetric_strain"])), **style)
    for k, (curve, label) in enumerate(zip(curves, labels)):
        if curve is None:
            continue
        g = _pct(curve["shear_strain"])
        top.plot(g, curve["stress_ratio"], "-", color=f"C{k % 10}", label=label)
        bottom.plot(g, _pct(curve["volumetric_strain"]), "-", color=f"C{k % 10}", label=label)
    if paper:
        p, d = PAPER["peak_stress_ratio"], PAPER["dilation_onset_strain"]
        top.axhline(p["dem"], color=PAPER_COLOR, ls="--", lw=1, label=f"paper peak, DEM {p['dem']}")
        top.axhline(p["test"], color=PAPER_COLOR, ls=":", lw=1, label=f"paper peak, test {p['test']}")
        bottom.axvline(100 * d["dem"], color=PAPER_COLOR, ls="--", lw=1, label="paper dilation onset, DEM")
        bottom.axvline(100 * d["test"], color=PAPER_COLOR, ls=":", lw=1, label="paper dilation onset, test")
    _label_panels(fig, top, bottom, "stress ratio tau / sigma_v [-]", "volumetric strain eps_v [%] (contraction +)",
                  "stress-strain, runs compared")
    written.append(_save(fig, out, "stress_strain"))

    fig = _figure("principal")
    ax = fig.subplots()
    for k, (curve, label) in enumerate(zip(curves, labels)):
        if curve is None:
            continue
        sigma = _principal_stresses(curve) / 1e3
        g = _pct(curve["shear_strain"])
        ax.plot(g, sigma[:, 0], "-", color=f"C{k % 10}", label=f"{label}: sigma_1")
        ax.plot(g, sigma[:, 2], ":", color=f"C{k % 10}", label=f"{label}: sigma_3")
    ax.set_xlabel("shear strain gamma [%]")
    ax.set_ylabel("principal stress [kPa] (compression +)")
    ax.set_title("major (solid) and minor (dotted) principal stresses, runs compared")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    written.append(_save(fig, out, "principal"))

    fig = _figure("rotation")
    ax = fig.subplots()
    for k, (curve, label) in enumerate(zip(curves, labels)):
        if curve is None:
            continue
        g = _pct(curve["shear_strain"])
        ax.plot(g, curve["psi_deg"], "-", color=f"C{k % 10}", label=f"{label}: psi")
        ax.plot(g, curve["xi_deg"], "--", color=f"C{k % 10}", label=f"{label}: xi")
    if paper:
        ax.axhline(PAPER["psi_deg_plateau"], color=PAPER_COLOR, ls="-.", lw=1, label="paper psi ~35 deg")
        ax.axhspan(*PAPER["xi_deg"], color=PAPER_COLOR, alpha=0.2, lw=0, label="paper xi 43-45 deg")
    ax.set_xlabel("shear strain gamma [%]")
    ax.set_ylabel("angle from the vertical [deg]")
    ax.set_title("psi (solid) and xi (dashed), runs compared")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    written.append(_save(fig, out, "rotation"))

    written.append(_draw_uniformity(runs, curves, labels, out))
    rings = [ring_forces.curves(run.shear_config, curve) if curve is not None else None
             for run, curve in zip(runs, curves)]
    if any(r is not None for r in rings):
        written.append(_draw_ring_forces(curves, rings, labels, out))
    return written, notes


def _draw_uniformity(runs, curves, labels, out: Path) -> Path:
    """uniformity.png: each run's displacement profile at its last shear record, as the fraction of the
    bottom's displacement relative to the top that each layer carries (1 - z / H for uniform shear),
    and the uniformity measure (tdem.results.layers) against shear strain."""
    fig = _figure("uniformity")
    left, right = fig.subplots(1, 2)
    for k, (run, curve, label) in enumerate(zip(runs, curves, labels)):
        if curve is None or "layer_displacement" not in curve or "uniformity" not in curve:
            continue
        color = f"C{k % 10}"
        layers_u = curve["layer_displacement"][-1]  # (layers, 2): along and across the shear
        imposed = curve["shear_strain"][-1] * curve["height"][-1]  # the bottom relative to the top
        # The apparatus's top cap stays put; a periodic cell's bottom images do and its top ones move by -imposed.
        periodic = (run.config.get("specimen") or {}).get("kind") == "periodic"
        fraction = (layers_u[:, 0] + (imposed if periodic else 0.0)) / imposed if imposed else layers_u[:, 0] * np.nan
        height = (np.arange(len(fraction)) + 0.5) / len(fraction)
        gamma = _pct(curve["shear_strain"][-1])
        left.plot(fraction, height, "-o", ms=3, color=color, label=f"{label} (gamma {gamma:.0f} %)")
        right.plot(_pct(curve["shear_strain"]), curve["uniformity"], "-", color=color, label=label)
    left.plot([1.0, 0.0], [0.0, 1.0], "--", color="k", lw=0.8, label="uniform shear")
    left.set_xlabel("layer displacement / the bottom's relative to the top [-]")
    left.set_ylabel("layer mid-height / H [-]")
    right.set_xlabel("shear strain gamma [%]")
    right.set_ylabel("uniformity: largest local shear strain / mean [-]")
    for ax in (left, right):
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.suptitle("uniformity of the shear, runs compared")
    return _save(fig, out, "uniformity")


def _draw_ring_forces(curves, rings, labels, out: Path) -> Path:
    """ring_forces.png: the ring stack's force on the sand against shear strain, one colour a run:
    the radial push the rings carry (above) and their net force along the shear (below), summed over
    the rings (tdem.results.ring_forces)."""
    fig = _figure("ring_forces")
    top, bottom = fig.subplots(2, 1, sharex=True)
    for k, (curve, ring, label) in enumerate(zip(curves, rings, labels)):
        if ring is None:
            continue
        g = _pct(curve["shear_strain"])
        top.plot(g, ring["push"], "-", color=f"C{k % 10}", label=label)
        bottom.plot(g, ring["along"], "-", color=f"C{k % 10}", label=label)
    _label_panels(fig, top, bottom, "radial push of the rings [N]", "rings' net force along the shear [N]",
                  "force of the ring stack on the sand (sum over the rings), runs compared")
    return _save(fig, out, "ring_forces")
