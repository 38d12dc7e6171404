"""``tdem report``: a run's figures and summary files; ``tdem report --compare``: several runs overlaid.

Reads runs through tdem.results.summary and draws them with tdem.results.figures
(matplotlib's object API, no pyplot, no process-wide backend); the comparison
labels each run by the config values in which the runs differ, the lateral
boundary first.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tdem.results.summary import (DEFAULT_AT, PLATEAU_FRACTION, RunData, fmt_number, fmt_percent, fmt_plateau,
                                  json_safe, read_run, shear_curve, summarize, write_summary)
# ----------------------------------------------------------------------------- the whole report


def report(run_dir: str | Path, *, at=DEFAULT_AT, out: str | Path | None = None) -> tuple[list[Path], list[str]]:
    """Write RUN_DIR/report/ (or ``out``): the figures, summary.json and summary.md.

    Returns (written paths, notes on what could not be drawn or reported).
    """
    from tdem.results import figures

    run = read_run(run_dir)
    out = Path(run.path).parent / "report" if out is None else Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(run, at)
    written, notes = figures.draw_all(run, summary, out, at)
    summary["notes"] = summary["notes"] + notes
    written += list(write_summary(summary, out))
    return written, summary["notes"]


# Keys a run may lack because it was written before they existed, and the value it then ran with.
ADDED_KEYS = {"ring.motion": "free", "specimen.kind": "cylinder"}
# The lateral boundary is what a reader compares: labelled by name (``free rings``, ``driven rings``,
# ``periodic cell``) in place of the keys it stands for. A periodic cell has no rings, caps or gravity:
# beside one, those keys are the boundary too.
BOUNDARY = "boundary"
CELL_KEYS = ("ring.", "caps.", "contact.ball_facet.", "contact.ball_pebble.", "simulation.gravity",
             "specimen.ring_cover", "specimen.cell_width")


def boundary_label(flat: dict) -> str:
    return "periodic cell" if flat.get("specimen.kind") == "periodic" else f"{flat.get('ring.motion')} rings"


def config_differences(runs: list[RunData]) -> list[str]:
    """A label per run naming the config values in which the runs differ (viz and output left out);
    the lateral boundary by its name (boundary_label), first."""
    flat = [{**ADDED_KEYS, **_flatten(r.config)} for r in runs]
    for f in flat:
        f[BOUNDARY] = boundary_label(f)
    periodic = any(f["specimen.kind"] == "periodic" for f in flat)
    stands_for = ("ring.motion", "specimen.kind") + (CELL_KEYS if periodic else ())
    keys = sorted({k for f in flat for k in f if not k.startswith(stands_for)}, key=lambda k: (k != BOUNDARY, k))
    differ = [k for k in keys if not k.startswith(("viz.", "output."))
              and len({json.dumps(f.get(k), sort_keys=True) for f in flat}) > 1]
    labels = []
    for run, f in zip(runs, flat):
        parts = [f[k] if k == BOUNDARY else f"{k}={_short(f.get(k))}" for k in differ[:3]]
        if len(differ) > 3:
            parts.append(f"+{len(differ) - 3} more")
        labels.append(", ".join(parts) if parts else run.path.parent.name)
    if len(set(labels)) < len(labels):  # same configs: the directory names tell them apart
        labels = [f"{run.path.parent.name}: {label}" for run, label in zip(runs, labels)]
    return labels


def _flatten(table, prefix: str = "") -> dict:
    out = {}
    if isinstance(table, dict):
        for key, value in table.items():
            out.update(_flatten(value, f"{prefix}{key}."))
    elif isinstance(table, list) and table and all(isinstance(v, dict) for v in table):
        for i, value in enumerate(table):
            out.update(_flatten(value, f"{prefix}{i}."))
    else:
        out[prefix[:-1]] = table
    return out


def _short(value) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def inside_numbers(run: RunData) -> dict:
    """What the boundary does to the specimen, at the last shear record: the uniformity (tdem.results.layers)
    and the stress ratio the measurement spheres read less the caps' (their mean tensor in the shear frame,
    sigma'_xz / sigma'_zz; a periodic cell's one region is the cell, so zero there)."""
    from tdem.results import analysis

    curve = shear_curve(run)
    out = {"uniformity_end": None, "spheres_minus_caps_end": None}
    if curve is None or len(curve["shear_strain"]) < 2:
        return out
    if "uniformity" in curve:
        out["uniformity_end"] = float(curve["uniformity"][-1])
    if "measure_stress" in curve and "stress_ratio" in curve:
        tensor = analysis.to_shear_frame(np.asarray(curve["measure_stress"][-1]).mean(axis=0), run.shear_direction_rad)
        out["spheres_minus_caps_end"] = float(tensor[0, 2] / tensor[2, 2]) - float(curve["stress_ratio"][-1])
    return out


def compare(run_dirs, out_dir: str | Path, *, at=DEFAULT_AT, reference=None) -> tuple[list[Path], list[str]]:
    """Overlaid curves of several runs in OUT (labelled by their config differences), compare.json/.md.

    reference: (label, curves) of a lab curve drawn under the runs' stress-strain curves
    (``tdem report --compare OUT --lab LAB.csv``; tdem.studies.calibrate.read_lab reads one).
    """
    from tdem.results import figures, ring_forces

    runs = [read_run(d) for d in run_dirs]
    labels = config_differences(runs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summaries = [summarize(r, at) for r in runs]
    written, notes = figures.draw_compare(runs, labels, out, reference=reference)
    rings = [ring_forces.summary(r.shear_config, shear_curve(r)) for r in runs]
    inside = [inside_numbers(r) for r in runs]
    table = [{"label": label, **s, **ring, **more} for label, s, ring, more in zip(labels, summaries, rings, inside)]
    (out / "compare.json").write_text(json.dumps(json_safe(table), indent=2, allow_nan=False) + "\n")
    lines = ["# tdem report --compare", "", "| run | label | peak tau/sigma_v | at strain | contraction to dilation "
             f"| max contraction | eps_v within {100 * PLATEAU_FRACTION:g} % of it | ring push, shear start / end [N] "
             "| rings' force along the shear, end [N] |", "|---|---|---|---|---|---|---|---|---|"]
    for label, s, ring in zip(labels, summaries, rings):
        push = "-" if ring["ring_push_start"] is None else \
            f"{ring['ring_push_start']:.2f} / {ring['ring_push_end']:.2f}"
        lines.append(f"| {s['run']} | {label} | {fmt_number(s['peak_stress_ratio'])} | {fmt_percent(s['peak_strain'])} | "
                     f"{fmt_percent(s['dilation_onset_strain'])} | {fmt_percent(s['max_contraction'], 2)} | "
                     f"{fmt_plateau(s['contraction_plateau'])} | {push} | {fmt_number(ring['ring_force_along_end'])} |")
    lines += ["", "| label | psi at 15 % [deg] | xi at 15 % [deg] | uniformity, end of shear | "
              "measurement spheres' tau/sigma_v - the caps', end of shear |", "|---|---|---|---|---|"]
    for label, s, more in zip(labels, summaries, inside):
        at15 = next((row for row in s["at"] if abs(row["shear_strain"] - 0.15) < 1e-9), {})
        lines.append(f"| {label} | {fmt_number(at15.get('psi_deg'), '.1f')} | {fmt_number(at15.get('xi_deg'), '.1f')} | "
                     f"{fmt_number(more['uniformity_end'], '.2f')} | {fmt_number(more['spheres_minus_caps_end'], '.3f')} |")
    if reference is not None:  # what was drawn under the runs, recorded beside them
        label, curves = reference
        gamma = curves["shear_strain"]
        lines += ["", f"Drawn under the runs: {label}, {len(gamma)} points, shear strain "
                      f"{fmt_percent(float(gamma[0]))} to {fmt_percent(float(gamma[-1]))} (reference.json)."]
        (out / "reference.json").write_text(json.dumps(json_safe(
            {"label": label, "points": len(gamma), "curves": {k: list(map(float, v)) for k, v in curves.items()}}),
            indent=1, allow_nan=False) + "\n")
        written.append(out / "reference.json")
    (out / "compare.md").write_text("\n".join(lines) + "\n")
    written += [out / "compare.json", out / "compare.md"]
    for label, s in zip(labels, summaries):
        notes += [f"{label}: {n}" for n in s["notes"]]
    return written, notes
