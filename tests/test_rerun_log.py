"""RerunLogger: what it writes, read back with rerun's own .rrd reader (rerun-sdk 0.41)."""

import dataclasses
import socket
import time

import numpy as np
import pytest
from rerun.chunk import RrdReader

from tdem.viz.rerun_log import RerunLogger
from viz_helpers import example_frame


def free_port() -> int:
    """A localhost TCP port with nothing listening on it (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def chunks(path):
    return list(RrdReader(path).stream())


def rows_at_step(all_chunks, entity: str, column: str, step: int) -> list:
    """Values of `column` in the temporal rows of `entity` logged at `step`."""
    values = []
    for chunk in all_chunks:
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        if column not in batch.column_names:
            continue
        steps = batch.column("step").to_pylist()
        values += [v for s, v in zip(steps, batch.column(column).to_pylist()) if s == step]
    return values


def static_value(all_chunks, entity: str, column: str):
    """The last static value of `entity`'s `column` (static data is last-write-wins)."""
    values = [v for chunk in all_chunks if chunk.entity_path == entity and chunk.is_static
              and column in chunk.to_record_batch().column_names
              for v in chunk.to_record_batch().column(column).to_pylist()]
    if not values:
        raise KeyError(f"{entity}:{column}")
    return values[-1]


def log_frames(logger, n=40, steps=(0, 100, 200)):
    frames = [example_frame(n=n, seed=k, step=step, time=step * 1e-6) for k, step in enumerate(steps)]
    for frame in frames:
        logger.log(frame)
    logger.close()
    return frames


def test_save_mode_writes_entities_readable_by_rerun(tmp_path):
    # Two loggers at once: each has its own RecordingStream and file.
    first, second = RerunLogger(tmp_path / "a"), RerunLogger(tmp_path / "b", color_by="stage")
    frames = log_frames(first, n=40)
    log_frames(second, n=25)
    assert first.path == tmp_path / "a" / "tdem.rrd" and first.mode == "save" and first.url is None

    reader = RrdReader(first.path)
    assert len(reader.recordings()) == 1 and reader.blueprints()
    data = chunks(first.path)
    entities = {c.entity_path for c in data}
    assert {"/world/particles", "/world/forces", "/world/rings", "/world/caps", "/rose/force/bar",
            "/rose/density/bar", "/rose/polar/force", "/plots/stress_ratio", "/plots/vertical_stress"} <= entities
    (positions,) = rows_at_step(data, "/world/particles", "Points3D:positions", 100)
    assert len(positions) == 40
    np.testing.assert_allclose(positions, frames[1].position, rtol=1e-6)  # logged as float32
    assert len(static_value(data, "/world/particles", "Points3D:radii")) == 40
    (strips,) = rows_at_step(data, "/world/forces", "LineStrips3D:strips", 200)
    assert len(strips) == frames[2].contact_count
    (rings,) = rows_at_step(data, "/world/rings", "LineStrips3D:strips", 0)
    assert len(rings) == 2 * frames[0].ring_position.shape[0] and len(rings[0]) == 65
    assert rows_at_step(data, "/plots/stress_ratio", "Scalars:scalars", 200) == [[pytest.approx(2.1)]]
    assert static_value(data, "/plots/stress_ratio", "SeriesLines:names") == ["stress_ratio"]
    (times,) = {tuple(c.to_record_batch().column("sim_time").to_pylist()) for c in data
                if c.entity_path == "/plots/stress_ratio" and not c.is_static}
    assert [t.total_seconds() for t in times] == pytest.approx([0.0, 1e-4, 2e-4])

    other = chunks(second.path)
    (positions,) = rows_at_step(other, "/world/particles", "Points3D:positions", 0)
    assert len(positions) == 25


def test_forces_option_selects_contacts(tmp_path):
    above = RerunLogger(tmp_path / "above", forces="above_mean")
    (frame,) = log_frames(above, steps=(7,))
    (strips,) = rows_at_step(chunks(above.path), "/world/forces", "LineStrips3D:strips", 7)
    assert len(strips) == np.count_nonzero(frame.contact_force > frame.contact_force.mean())
    none = RerunLogger(tmp_path / "none", forces="none")
    log_frames(none, steps=(7,))
    assert "/world/forces" not in {c.entity_path for c in chunks(none.path)}


def test_connect_with_nothing_listening_warns_promptly_and_still_writes_the_file(tmp_path):
    url = f"rerun+http://127.0.0.1:{free_port()}/proxy"
    start = time.perf_counter()
    with pytest.warns(RuntimeWarning, match="no Rerun viewer answers"):
        logger = RerunLogger(tmp_path, mode="connect", url=url)
    log_frames(logger, n=30, steps=(0, 1))
    assert time.perf_counter() - start < 10.0
    assert logger.mode == "save" and logger.url is None
    (positions,) = rows_at_step(chunks(logger.path), "/world/particles", "Points3D:positions", 1)
    assert len(positions) == 30


def test_serve_then_connect_streams_to_the_served_recording(tmp_path, capsys):
    port = free_port()
    server = RerunLogger(tmp_path / "server", mode="serve", port=port)
    assert server.url == f"rerun+http://127.0.0.1:{port}/proxy"
    assert server.url in capsys.readouterr().out
    client = RerunLogger(tmp_path / "client", mode="connect", url=server.url)
    assert client.mode == "connect" and client.url == server.url
    start = time.perf_counter()
    log_frames(client, n=10, steps=(3,))
    log_frames(server, n=10, steps=(3,))
    assert time.perf_counter() - start < 10.0
    for logger in (client, server):
        (positions,) = rows_at_step(chunks(logger.path), "/world/particles", "Points3D:positions", 3)
        assert len(positions) == 10


def test_particle_count_change_relogs_static_radii(tmp_path):
    logger = RerunLogger(tmp_path)
    frame = example_frame(n=20)
    logger.log(frame)
    logger.log(dataclasses.replace(example_frame(n=25, seed=4), step=1))
    logger.close()
    assert len(static_value(chunks(logger.path), "/world/particles", "Points3D:radii")) == 25
