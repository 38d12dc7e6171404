"""HDF5 results (the output contract of design.md) and state checkpoints.

The writer appends one row per record and flushes after each, so a run that
fails keeps everything it recorded up to the failure.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from . import __version__

# The `units` attribute of every /series, /snapshots and /trajectory dataset
# (SI, design.md conventions; "1" for dimensionless numbers and indices, "deg"
# only for derived angles whose name ends in _deg). Readers fall back to this
# table for files written before the attribute existed.
UNITS: dict[str, str] = {
    # /series
    "time": "s", "step": "1", "stage": "1",
    "shear_strain": "1", "shear_strain_x": "1", "shear_strain_y": "1",
    "vertical_stress": "Pa", "shear_stress": "Pa", "shear_stress_x": "Pa", "shear_stress_y": "Pa",
    "stress_ratio": "1", "volumetric_strain": "1", "height": "m", "porosity": "1",
    "coordination_number": "1", "psi_deg": "deg", "xi_deg": "deg", "measure_stress": "Pa",
    "sigma_1": "Pa", "sigma_2": "Pa", "sigma_3": "Pa", "xi_boundary_deg": "deg",
    "force_orientation_deg": "deg",
    # /snapshots/<step> and /trajectory
    "position": "m", "radius": "m", "velocity": "m/s", "angular_velocity": "rad/s", "displacement": "m",
    "ring_position": "m", "contact_pairs": "1", "contact_force": "N", "contact_normal": "1",
    "contact_point": "m",
}


def units_of(name: str, dataset=None) -> str:
    """Unit of a results.h5 dataset: its `units` attribute, else UNITS, else "" (unknown)."""
    if dataset is not None and "units" in dataset.attrs:
        value = dataset.attrs["units"]
        return value.decode() if isinstance(value, bytes) else str(value)
    if name in UNITS:
        return UNITS[name]
    return "deg" if name.endswith("_deg") else ""


class ResultsWriter:
    """Writes DIR/results.h5: /series, /trajectory, /snapshots and root attributes."""

    def __init__(self, path: str | Path, *, config_text: str, arch: str, stage_names: tuple[str, ...]):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.file = h5py.File(self.path, "w")
        self.file.attrs["config"] = config_text
        self.file.attrs["tdem_version"] = __version__
        self.file.attrs["arch"] = arch
        self.series = self.file.require_group("series")
        self.series.attrs["stage_names"] = list(stage_names) or [""]

    def _append(self, group: h5py.Group, name: str, value: np.ndarray) -> None:
        value = np.asarray(value)
        if name not in group:
            group.create_dataset(name, shape=(0, *value.shape), maxshape=(None, *value.shape),
                                 dtype=value.dtype, chunks=(max(1, min(64, 2**20 // max(value.nbytes, 1))),
                                                            *value.shape))
            group[name].attrs["units"] = units_of(name)
        data = group[name]
        data.resize(data.shape[0] + 1, axis=0)
        data[-1] = value

    def append_series(self, row: dict[str, float | np.ndarray]) -> None:
        """One record of /series/<name> (every row must carry the same names)."""
        for name, value in row.items():
            self._append(self.series, name, value)
        self.file.flush()

    def append_trajectory(self, time: float, position: np.ndarray, velocity: np.ndarray,
                          angular_velocity: np.ndarray) -> None:
        """One frame of /trajectory: time (T,), position/velocity/angular_velocity (T, N, 3)."""
        group = self.file.require_group("trajectory")
        self._append(group, "time", np.float64(time))
        self._append(group, "position", position)
        self._append(group, "velocity", velocity)
        self._append(group, "angular_velocity", angular_velocity)
        self.file.flush()

    def write_snapshot(self, step: int, datasets: dict[str, np.ndarray], attrs: dict) -> None:
        """/snapshots/<step>/ with the given datasets and attributes."""
        group = self.file.require_group("snapshots")
        name = str(int(step))
        if name in group:
            del group[name]
        snap = group.create_group(name)
        for key, value in datasets.items():
            snap.create_dataset(key, data=np.asarray(value), compression="gzip", compression_opts=1)
            snap[key].attrs["units"] = units_of(key)
        for key, value in attrs.items():
            snap.attrs[key] = value
        self.file.flush()

    def set_attrs(self, **attrs) -> None:
        for key, value in attrs.items():
            self.file.attrs[key] = value
        self.file.flush()

    def close(self) -> None:
        if self.file.id.valid:
            self.file.close()


def save_checkpoint(path: str | Path, arrays: dict[str, np.ndarray], *, config_text: str) -> None:
    """Write a State.to_arrays() dict (exact) with the config that produced it."""
    with h5py.File(path, "w") as f:
        f.attrs["config"] = config_text
        f.attrs["tdem_version"] = __version__
        for name, value in arrays.items():
            f.create_dataset(name, data=value)


def load_checkpoint(path: str | Path) -> tuple[dict[str, np.ndarray], str]:
    """Read a checkpoint: (arrays, config text)."""
    with h5py.File(path, "r") as f:
        return {name: f[name][()] for name in f}, str(f.attrs["config"])
