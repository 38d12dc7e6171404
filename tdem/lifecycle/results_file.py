"""HDF5 results (docs/reference/results-file.md) and state checkpoints.

The writer appends one row per record and flushes after each, so a run that
fails keeps everything it recorded up to the failure. A row is written whole:
every /series dataset grows inside one ``interrupts.critical()`` block, and
``/series`` attribute ``rows`` is set after the last of them (what a reader
whose writer was killed mid-row should trust). A new run creates the file
(``w-``: never truncates one); ``--resume`` opens it with ``r+``.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from tdem import __version__
from tdem.lifecycle.signals import critical

# The `units` attribute of every /series, /snapshots and /trajectory dataset
# (SI, conventions.md; "1" for dimensionless numbers and indices, "deg"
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
    "layer_displacement": "m", "layer_porosity": "1", "shear_stress_top": "Pa", "shear_stress_bottom": "Pa",
    "slip_top": "1", "slip_bottom": "1", "uniformity": "1",
    "ring_force": "N",  # (R, 3) each ring's force on the sand: x, y, radial push (tdem.apparatus.rings)
    # /snapshots/<step> and /trajectory
    "position": "m", "radius": "m", "velocity": "m/s", "angular_velocity": "rad/s", "displacement": "m",
    "ring_position": "m", "contact_pairs": "1", "contact_force": "N", "contact_normal": "1",
    "contact_point": "m", "grip_position": "m", "grip_radius": "m",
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
    """Writes DIR/results.h5: /series, /trajectory, /snapshots and root attributes.

    append: continue an existing file (``--resume``) instead of creating a new one.
    """

    def __init__(self, path: str | Path, *, config_text: str, arch: str, stage_names: tuple[str, ...],
                 precision: str = "f64", append: bool = False):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with critical():
            if append:
                self.file = h5py.File(self.path, "r+")
                self.series = self.file.require_group("series")
            else:
                self.file = h5py.File(self.path, "w-")
                self.file.attrs["config"] = config_text
                self.file.attrs["tdem_version"] = __version__
                self.file.attrs["arch"] = arch
                self.file.attrs["precision"] = precision
                self.series = self.file.require_group("series")
                self.series.attrs["stage_names"] = list(stage_names) or [""]
                self.series.attrs["rows"] = 0
                self.file.flush()

    @property
    def rows(self) -> int:
        """Complete /series rows written."""
        return int(self.series.attrs.get("rows", 0))

    def snapshot_names(self) -> list[str]:
        return sorted(self.file["snapshots"].keys(), key=int) if "snapshots" in self.file else []

    def truncate(self, rows: int, trajectory_rows: int, keep_snapshots: list[str]) -> None:
        """Cut /series and /trajectory back to a checkpoint's rows and drop snapshots written after it."""
        with critical():
            for data in self.series.values():
                if isinstance(data, h5py.Dataset) and data.shape[0] > rows:
                    data.resize(rows, axis=0)
            self.series.attrs["rows"] = rows
            if "trajectory" in self.file:
                for data in self.file["trajectory"].values():
                    if data.shape[0] > trajectory_rows:
                        data.resize(trajectory_rows, axis=0)
            keep = set(keep_snapshots)
            for name in self.snapshot_names():
                if name not in keep:
                    del self.file["snapshots"][name]
            self.file.flush()

    @staticmethod
    def _create(group: h5py.Group, name: str, value: np.ndarray) -> h5py.Dataset:
        """An empty, growable dataset for rows shaped like ``value``, with its units attribute."""
        dataset = group.create_dataset(name, shape=(0, *value.shape), maxshape=(None, *value.shape),
                                       dtype=value.dtype, chunks=(max(1, min(64, 2**20 // max(value.nbytes, 1))),
                                                                  *value.shape))
        dataset.attrs["units"] = units_of(name)
        return dataset

    def seed_series(self, columns: dict[str, np.ndarray], rows: int) -> None:
        """Start /series with ``rows`` rows copied from another run (``--from``)."""
        with critical():
            for name, data in columns.items():
                data = np.asarray(data)[:rows]
                dataset = self._create(self.series, name, data[0] if len(data) else np.zeros(data.shape[1:],
                                                                                             data.dtype))
                dataset.resize(len(data), axis=0)
                dataset[:] = data
            label_dimensions(self.file)
            self.series.attrs["rows"] = rows
            self.file.flush()

    def _append(self, group: h5py.Group, name: str, value: np.ndarray) -> bool:
        """One row more of ``group/name``; True when this created the dataset."""
        value = np.asarray(value)
        created = name not in group
        data = self._create(group, name, value) if created else group[name]
        data.resize(data.shape[0] + 1, axis=0)
        data[-1] = value
        return created

    def append_series(self, row: dict[str, float | np.ndarray]) -> None:
        """One record of /series/<name> (every row must carry the same names), all datasets or none."""
        values = {name: np.asarray(value) for name, value in row.items()}  # conversions fail before writing
        with critical():
            created = [self._append(self.series, name, value) for name, value in values.items()]
            if any(created):
                label_dimensions(self.file)
            self.series.attrs["rows"] = self.rows + 1
            self.file.flush()

    def append_trajectory(self, time: float, position: np.ndarray, velocity: np.ndarray,
                          angular_velocity: np.ndarray) -> None:
        """One frame of /trajectory: time (T,), position/velocity/angular_velocity (T, N, 3)."""
        with critical():
            group = self.file.require_group("trajectory")
            self._append(group, "time", np.float64(time))
            self._append(group, "position", position)
            self._append(group, "velocity", velocity)
            self._append(group, "angular_velocity", angular_velocity)
            self.file.flush()

    @property
    def trajectory_rows(self) -> int:
        return int(self.file["trajectory"]["time"].shape[0]) if "trajectory" in self.file else 0

    def write_snapshot(self, step: int, datasets: dict[str, np.ndarray], attrs: dict) -> None:
        """/snapshots/<step>/ with the given datasets and attributes."""
        with critical():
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

    def set_attrs(self, group: str = "/", **attrs) -> None:
        with critical():
            for key, value in attrs.items():
                self.file[group].attrs[key] = value
            self.file.flush()

    def close(self) -> None:
        with critical():
            if self.file.id.valid:
                self.file.close()


# The axes of /series beyond the first (one record each), named as netCDF dimensions, so that
# xarray.open_dataset(path, group="series", engine="h5netcdf") reads the group without tdem. Their
# scales live in the root group, where netCDF lets every group see them.
SERIES_AXES = {
    "measure_stress": ("sphere", "tensor_row", "tensor_column"),  # (spheres, 3, 3) [Pa]
    "layer_displacement": ("layer", "shear_component"),  # (layers, 2) [m]: along and across the shear
    "layer_porosity": ("layer",),
    "ring_force": ("ring", "force_component"),
}
COORDINATES = "shear_strain"  # each record's shear strain: an auxiliary coordinate of every series variable


def label_dimensions(file: h5py.File) -> None:
    """Attach HDF5 dimension scales to /series: ``step`` along the records, a named scale for every other
    axis (SERIES_AXES, else ``<name>_axis<k>``), and ``coordinates = "shear_strain"`` (CF), idempotently."""
    series = file.get("series")
    if series is None or "step" not in series:
        return
    step = series["step"]
    if not step.is_scale:
        step.make_scale("step")
    for name, data in series.items():
        if name == "step" or not isinstance(data, h5py.Dataset):
            continue
        if not len(data.dims[0]):
            data.dims[0].attach_scale(step)
        names = SERIES_AXES.get(name, ())
        for axis in range(1, data.ndim):
            if len(data.dims[axis]):
                continue
            size = data.shape[axis]
            dim = names[axis - 1] if axis - 1 < len(names) else f"{name}_axis{axis}"
            if dim in file and file[dim].shape != (size,):
                dim = f"{dim}_{size}"
            if dim not in file:
                scale = file.create_dataset(dim, data=np.arange(size, dtype=np.int64))
                scale.attrs["units"] = "1"
                scale.make_scale(dim)
            data.dims[axis].attach_scale(file[dim])
        if name != COORDINATES and COORDINATES in series and "coordinates" not in data.attrs:
            data.attrs["coordinates"] = COORDINATES
