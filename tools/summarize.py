"""Summarise a specimen run's results.h5: per-stage steps and wall time, peak stress ratio,
the strain at the change from contraction to dilation, and psi/xi at chosen shear strains.

    python tools/summarize.py RUN_DIR [--at 0.05 0.15 0.20]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import h5py
import numpy as np


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--at", type=float, nargs="+", default=[0.05, 0.15, 0.20, 0.40])
    args = parser.parse_args()
    # locking=False: the file of a run still in progress can be read too.
    with h5py.File(Path(args.run_dir) / "results.h5", "r", locking=False) as f:
        s = f["series"]
        names = [str(n) for n in s.attrs["stage_names"]]
        stage = s["stage"][:]
        step = s["step"][:]
        seconds = s.attrs.get("stage_seconds")
        for k, name in enumerate(names):
            rows = np.flatnonzero(stage == k)
            if not len(rows):
                continue
            wall = f", {seconds[k]:.0f} s wall" if seconds is not None and k < len(seconds) else ""
            print(f"{name}: steps {step[rows[0]]}..{step[rows[-1]]}{wall}")
        shear = stage == names.index("shear") if "shear" in names else np.zeros_like(stage, bool)
        if not shear.any():
            return
        gamma = s["shear_strain"][shear]
        ratio = s["stress_ratio"][shear]
        ev = s["volumetric_strain"][shear]
        psi, xi = s["psi_deg"][shear], s["xi_deg"][shear]
        peak = int(np.argmax(ratio))
        turn = int(np.argmax(ev))  # largest contraction: contraction turns to dilation here
        print(f"peak stress ratio {ratio[peak]:.3f} at shear strain {100 * gamma[peak]:.1f} %")
        print(f"contraction -> dilation at shear strain {100 * gamma[turn]:.1f} % (max contraction {100 * ev[turn]:.2f} %)")
        print(f"vertical stress in shear: {s['vertical_stress'][shear].min() / 1e3:.1f}..{s['vertical_stress'][shear].max() / 1e3:.1f} kPa")
        for g in args.at:
            if g <= gamma.max():
                i = int(np.argmin(np.abs(gamma - g)))
                print(f"  gamma {100 * gamma[i]:5.1f} %: tau/sigma {ratio[i]:.3f}, eps_v {100 * ev[i]:+.2f} %, "
                      f"psi {psi[i]:5.1f} deg, xi {xi[i]:5.1f} deg")


if __name__ == "__main__":
    main()
