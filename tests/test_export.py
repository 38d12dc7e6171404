"""tdem export: CSV equals /series, VTK and XDMF read back (by parsing the files here) equal the HDF5."""

from __future__ import annotations

import base64
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest

from tdem import cli, export
from tdem.io import UNITS

from report_helpers import write_run


def _snapshots(path):
    with h5py.File(path, "r") as f:
        return {int(k): {n: g[n][()] for n in g} | {"time": float(g.attrs["time"])} for k, g in f["snapshots"].items()}


def test_csv_round_trips_the_series_exactly(tmp_path):
    write_run(tmp_path)
    path = export.write_csv(tmp_path)
    header = path.read_text().splitlines()[0].split(",")
    assert header[:3] == ["time [s]", "step [1]", "stage [1]"] and "vertical_stress [Pa]" in header
    table = export.read_csv(path)
    with h5py.File(tmp_path / "results.h5", "r") as f:
        series = f["series"]
        for name in series:
            data = series[name][()]
            if data.ndim == 1:
                np.testing.assert_array_equal(table[name], data.astype(np.float64))  # NaN == NaN here
                assert f"{name} [{UNITS[name]}]" in header
        stress = series["measure_stress"][()]
        np.testing.assert_array_equal(table["measure_stress_3_xz"], stress[:, 3, 0, 2])
        assert sum(h.startswith("measure_stress_") for h in header) == 5 * 9
    assert np.isnan(table["volumetric_strain"][0])  # NaN before consolidation ends survives


def _decode(array: ET.Element) -> np.ndarray:
    """A binary VTK XML DataArray: base64 of a UInt64 byte count, then the raw little-endian values."""
    raw = base64.b64decode(array.text.strip())
    count = int(np.frombuffer(raw[:8], "<u8")[0])
    dtype = {"Float64": "<f8", "Int64": "<i8"}[array.get("type")]
    values = np.frombuffer(raw[8:8 + count], dtype)
    assert len(raw) == 8 + count
    components = int(array.get("NumberOfComponents", "1"))
    return values.reshape(-1, components) if components > 1 else values


def test_vtk_snapshots_hold_the_balls_contacts_and_fields_of_the_hdf5(tmp_path):
    write_run(tmp_path, snapshots_at=(0.05, 0.1))
    written = export.write_vtk(tmp_path)
    snaps = _snapshots(tmp_path / "results.h5")
    pvd = ET.parse(tmp_path / "snapshots.pvd").getroot()
    entries = pvd.find("Collection").findall("DataSet")
    assert [(float(e.get("timestep")), e.get("part")) for e in entries] == \
        [(snaps[s]["time"], part) for s in sorted(snaps) for part in ("0", "1")]
    assert set(written) == {tmp_path / e.get("file") for e in entries} | {tmp_path / "snapshots.pvd"}
    for step, snap in snaps.items():
        piece = ET.parse(tmp_path / "vtk" / f"snapshot_{step:09d}.vtp").getroot().find("PolyData/Piece")
        n, c = len(snap["position"]), len(snap["contact_pairs"])
        assert (int(piece.get("NumberOfPoints")), int(piece.get("NumberOfVerts")), int(piece.get("NumberOfLines"))) \
            == (n, n, c)
        np.testing.assert_array_equal(_decode(piece.find("Points/DataArray")), snap["position"])
        point = {a.get("Name"): _decode(a) for a in piece.find("PointData")}
        for name in ("radius", "velocity", "angular_velocity", "displacement"):
            np.testing.assert_array_equal(point[name], snap[name])
        lines = {a.get("Name"): _decode(a) for a in piece.find("Lines")}
        np.testing.assert_array_equal(lines["connectivity"].reshape(-1, 2), snap["contact_pairs"])
        np.testing.assert_array_equal(lines["offsets"], 2 * np.arange(1, c + 1))
        cell = {a.get("Name"): _decode(a) for a in piece.find("CellData")}
        np.testing.assert_array_equal(cell["contact_force"][n:], snap["contact_force"])
        assert np.all(cell["kind"][:n] == 0) and np.all(cell["kind"][n:] == 1)
        normal_force = np.abs(np.einsum("ij,ij->i", snap["contact_force"], snap["contact_normal"]))
        np.testing.assert_array_equal(cell["normal_force"][n:], normal_force)
        rings = ET.parse(tmp_path / "vtk" / f"rings_{step:09d}.vtp").getroot().find("PolyData/Piece")
        np.testing.assert_array_equal(_decode(rings.find("Points/DataArray")), snap["ring_position"])


def _resolve(item: ET.Element, base) -> np.ndarray:
    """An XDMF HDF DataItem "file.h5:/path" read with h5py, checked against its Dimensions."""
    file_name, dataset = item.text.strip().split(":", 1)
    with h5py.File(base / file_name, "r") as f:
        data = f[dataset][()]
    assert tuple(int(d) for d in item.get("Dimensions").split()) == data.shape
    assert item.get("Format") == "HDF" and int(item.get("Precision")) == data.dtype.itemsize
    return data


def test_xdmf_points_into_the_hdf5_for_every_snapshot(tmp_path):
    write_run(tmp_path, snapshots_at=(0.05,))
    path = export.write_xdmf(tmp_path)
    assert path == tmp_path / "results.xdmf"
    snaps = _snapshots(tmp_path / "results.h5")
    domain = ET.parse(path).getroot().find("Domain")
    collections = {g.get("Name"): g for g in domain.findall("Grid")}
    assert set(collections) == {"balls", "contacts", "rings"}
    for label, collection in collections.items():
        assert collection.get("CollectionType") == "Temporal"
        grids = collection.findall("Grid")
        assert [float(g.find("Time").get("Value")) for g in grids] == [snaps[s]["time"] for s in sorted(snaps)]
        for step, grid in zip(sorted(snaps), grids):
            snap = snaps[step]
            points = _resolve(grid.find("Geometry/DataItem"), tmp_path)
            topology = grid.find("Topology")
            if label == "balls":
                np.testing.assert_array_equal(points, snap["position"])
                assert topology.get("TopologyType") == "Polyvertex"
                assert int(topology.get("NumberOfElements")) == len(snap["position"])
                attributes = {a.get("Name"): (a, _resolve(a.find("DataItem"), tmp_path)) for a in grid.findall("Attribute")}
                for name in ("radius", "velocity", "angular_velocity", "displacement"):
                    element, values = attributes[name]
                    np.testing.assert_array_equal(values, snap[name])
                    assert element.get("Center") == "Node"
            elif label == "contacts":
                assert topology.get("TopologyType") == "Polyline" and topology.get("NodesPerElement") == "2"
                np.testing.assert_array_equal(_resolve(topology.find("DataItem"), tmp_path), snap["contact_pairs"])
                force = grid.find("Attribute")
                assert force.get("Center") == "Cell"
                np.testing.assert_array_equal(_resolve(force.find("DataItem"), tmp_path), snap["contact_force"])
            else:
                np.testing.assert_array_equal(points, snap["ring_position"])


def test_vtk_library_reads_the_exports_when_installed(tmp_path):
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import vtk_to_numpy

    write_run(tmp_path, snapshots_at=(0.05,))
    export.export(tmp_path, vtk=True, xdmf=True)
    snaps = _snapshots(tmp_path / "results.h5")
    last = max(snaps)
    reader = vtk.vtkXMLPolyDataReader()
    reader.SetFileName(str(tmp_path / "vtk" / f"snapshot_{last:09d}.vtp"))
    reader.Update()
    data = reader.GetOutput()
    assert data.GetNumberOfPoints() == len(snaps[last]["position"])
    np.testing.assert_array_equal(vtk_to_numpy(data.GetPointData().GetArray("radius")), snaps[last]["radius"])
    np.testing.assert_array_equal(vtk_to_numpy(data.GetPointData().GetArray("displacement")),
                                  snaps[last]["displacement"])
    xdmf = vtk.vtkXdmfReader()
    xdmf.SetFileName(str(tmp_path / "results.xdmf"))
    xdmf.Update()
    balls = xdmf.GetOutputDataObject(0).GetBlock(0)
    assert balls.GetNumberOfPoints() == len(snaps[min(snaps)]["position"])
    np.testing.assert_array_equal(vtk_to_numpy(balls.GetPointData().GetArray("radius")), snaps[min(snaps)]["radius"])


@pytest.mark.parametrize("flag", ["--csv", "--vtk", "--xdmf"])
def test_export_of_bad_input_exits_2_with_one_line(tmp_path, capsys, flag):
    (tmp_path / "results.h5").write_bytes(b"")
    assert cli.main(["export", str(tmp_path), flag]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tdem: export: ") and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_export_without_snapshots_says_so(tmp_path, capsys):
    write_run(tmp_path, snapshots_at=())
    with h5py.File(tmp_path / "results.h5", "a") as f:
        del f["snapshots"]
    assert cli.main(["export", str(tmp_path), "--vtk"]) == 2
    assert "no /snapshots" in capsys.readouterr().err
    assert cli.main(["export", str(tmp_path), "--csv"]) == 0
