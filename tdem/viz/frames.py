"""PNG frame sink, offline rendering of `results.h5` snapshots, and animations.

`FrameWriter` renders frames during a run; `render_run` (behind `tdem render
RUN_DIR`) renders the snapshots stored in a finished run's `results.h5`.
File names are `<view>_<step:09d>.png` under `<dir>/frames/`, so they sort by
step.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from tdem.results import analysis
from tdem.config import FRAME_VIEWS
from tdem.viz.frame import Frame

SLICE_HALF_WIDTH = 0.002  # [m] the paper's Fig. 11 slab, y = -2 to 2 mm


def rose_diagram(normal: np.ndarray, normal_force: np.ndarray, bin_width_deg: float = 10.0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contact-normal rose in the x-z plane as the three `Frame` arrays.

    A thin adapter over `tdem.results.analysis.rose_diagram` (projection on the x-z
    plane, shear along +x): orientation atan2(n_z, n_x) folded to [0, 180) deg,
    so 90 deg is vertical; normals along y have no x-z orientation and are
    left out.

    Args:
        normal: (C, 3) float64 contact normals.
        normal_force: (C,) float64 normal force magnitudes [N].
        bin_width_deg: bin width [deg]; must divide 180.

    Returns:
        bin_deg: (B,) float64 bin centres [deg], B = 180 / bin_width_deg.
        mean_force: (B,) float64 mean normal force of the contacts in each bin [N] (0 for an empty bin).
        density: (B,) float64 fraction of the binned contacts in each bin (all 0 without contacts).
    """
    rose = analysis.rose_diagram(np.asarray(normal, dtype=np.float64).reshape(-1, 3), normal_force,
                                 bin_width_deg=bin_width_deg)
    return rose.bin_deg, rose.mean_force, rose.density


# ----------------------------------------------------------------------------- results.h5 snapshots

def _dataset(group, name: str, shape_tail: tuple[int, ...], dtype=np.float64, *, rows: int = 0) -> np.ndarray:
    """Dataset `name` of `group` as an array, or zeros of shape (rows, *shape_tail) when it is absent."""
    if name in group:
        return np.asarray(group[name][()], dtype=dtype)
    return np.zeros((rows, *shape_tail), dtype=dtype)


def _text(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def snapshot_steps(h5) -> list[int]:
    """Steps of the snapshots in an open `results.h5` (h5py.File), ascending."""
    return sorted(int(name) for name in h5.get("snapshots", {}).keys())


def _series_scalars(h5, step: int) -> dict[str, float]:
    """The `/series` row recorded at `step` (or the latest before it) as {name: value}; {} if none."""
    series = h5.get("series")
    if series is None or "step" not in series:
        return {}
    steps = np.asarray(series["step"][()])
    rows = np.nonzero(steps <= step)[0]
    if rows.size == 0:
        return {}
    row = rows[-1]
    scalars = {}
    for name, data in series.items():
        if name in ("step", "stage", "time") or data.ndim != 1 or data.shape[0] != steps.shape[0]:
            continue
        scalars[name] = float(data[row])
    return scalars


def frame_from_snapshot(h5, step: int) -> Frame:
    """Build the `Frame` of snapshot `/snapshots/<step>` of an open `results.h5` (h5py.File).

    Contact segments join the centres of each `contact_pairs` row; the normal
    force is |contact_force . contact_normal|; the rose comes from
    `rose_diagram`; scalars are the `/series` row at (or just before) `step`.
    Missing velocity or displacement datasets read as zeros, missing ring,
    contact or grip datasets (a run with flat caps has no grips) as empty.
    """
    group = h5["snapshots"][str(step)]
    attrs = group.attrs
    position = np.asarray(group["position"][()], dtype=np.float64)
    n = position.shape[0]
    velocity = _dataset(group, "velocity", (3,), rows=n)
    displacement = _dataset(group, "displacement", (3,), rows=n)
    pairs = _dataset(group, "contact_pairs", (2,), dtype=np.int64)
    force = _dataset(group, "contact_force", (3,))
    normal = _dataset(group, "contact_normal", (3,))
    normal_force = np.abs(np.einsum("ij,ij->i", force, normal))
    bin_deg, mean_force, density = rose_diagram(normal, normal_force)
    ends = position[pairs[:, 1]]
    height = float(attrs["cap_top_z"]) - float(np.asarray(attrs["cap_bottom_position"])[2])
    starts = position[pairs[:, 0]]
    periodic = "cell_width" in attrs
    if periodic:  # a partner may be an image across a boundary; the cell is drawn centred on the z axis
        ends = 2.0 * _dataset(group, "contact_point", (3,)) - starts
        centre = np.array([0.5 * float(attrs["cell_width"])] * 2 + [0.0])
        position, starts, ends = position - centre, starts - centre, ends - centre
    return Frame(
        step=step, time=float(attrs["time"]), stage=_text(attrs["stage"]),
        position=position, radius=np.asarray(group["radius"][()], dtype=np.float64),
        displacement=displacement, velocity=velocity,
        contact_segments=np.stack([starts, ends], axis=1), periodic=periodic,
        contact_force=normal_force,
        ring_position=_dataset(group, "ring_position", (3,)),
        ring_inner_radius=float(attrs.get("ring_inner_radius", attrs["specimen_radius"])),
        ring_height=float(attrs.get("ring_height", 0.1 * height)),
        cap_top_z=float(attrs["cap_top_z"]), cap_bottom_position=np.asarray(attrs["cap_bottom_position"]),
        specimen_radius=float(attrs["specimen_radius"]),
        scalars=_series_scalars(h5, step),
        rose_bin_deg=bin_deg, rose_mean_force=mean_force, rose_density=density,
        grip_position=_dataset(group, "grip_position", (3,)), grip_radius=_dataset(group, "grip_radius", ()),
        failed="failure" in attrs,
    )


def iter_snapshot_frames(results_path: str | Path) -> Iterator[Frame]:
    """Yield the `Frame` of every snapshot in `results_path`, in step order."""
    import h5py

    with h5py.File(results_path, "r", locking=False) as h5:
        for step in snapshot_steps(h5):
            yield frame_from_snapshot(h5, step)


# ----------------------------------------------------------------------------- PNG sink

def specimen_extent(frame: Frame) -> float:
    """Height between the two cap faces [m], a gripped cap's face being the one its grips rest on.

    While a gripped specimen is generated, the planes stand in front of the
    grips, so the cap-to-cap height understates what the frames must show.
    """
    from tdem.viz.frame import cap_plates

    bottom, top = cap_plates(frame)
    return top.face_z - bottom.face_z


def frame_cameras(radius: float, height: float, resolution: tuple[int, int]):
    """(perspective, side) cameras of the frames for a specimen of `radius` and `height` [m] on z = 0.

    Both frame the specimen with its cap plates (`tdem.viz.frame.cap_plates`)
    and leave bands at the top and bottom for the title, the scale bar and the
    shear arrow; the side view (the slice, orthographic along +y) also leaves
    room for the bottom cap's travel, 40 % of a specimen height each way.
    """
    from tdem.viz.frame import CAP_THICKNESS
    from tdem.viz.render import Camera

    height = max(float(height), 1e-9)
    plate = CAP_THICKNESS * radius
    common = dict(resolution=resolution, z_bottom=-plate, margin_y=0.12)
    perspective = Camera.for_specimen(radius, height + 2.0 * plate, **common)
    side = Camera.for_specimen(radius + 0.4 * height, height + 2.0 * plate, azimuth_deg=-90.0, elevation_deg=0.0,
                               orthographic=True, **common)
    return perspective, side


def frame_path(out_dir: str | Path, view: str, step: int) -> Path:
    """`out_dir/frames/<view>_<step:09d>.png`."""
    return Path(out_dir) / "frames" / f"{view}_{step:09d}.png"


class FrameWriter:
    """Sink that renders each written `Frame` to `out_dir/frames/<view>_<step:09d>.png`.

    A frame is written when it is the first one or its step is at least
    `every` steps after the last written one, so a caller may offer every
    measurement. The camera is fixed at the first frame written (from its
    specimen radius and height, unless `camera` is given) so that successive
    frames line up in an animation.

    Args:
        out_dir: run directory; PNGs go to `out_dir/frames/`.
        every: minimum step interval between written frames.
        resolution: (width, height) [px].
        views: any of "cutaway", "forces", "slice" (force network of the
            |y| <= 2 mm slab seen side-on, orthographic, as in the paper's Fig. 11).
        camera: a `Camera` with this resolution, or None to frame the specimen.
        color_by: particle colouring of the cut-away view ("displacement", "velocity", "radius").
        color_range: (lo, hi) of the cut-away's colour bar [SI], the same for every
            frame; None: each frame's own range (frames then do not compare).
        force_range: (lo, hi) [N] of the force views' colours and widths, the same
            for every frame (`force_range_for_stress` gives the run's default);
            None: fixed at the first frame written from its largest force.
        forces: "above_mean" (the strong chains) or "all" contacts in the force view.
        height: specimen height [m] the cameras frame, e.g. the mould's, when it is
            more than the first frame's cap-to-cap extent (`specimen_extent`).
    """

    def __init__(self, out_dir: str | Path, every: int = 1, resolution: tuple[int, int] = (1280, 720),
                 views: Sequence[str] = FRAME_VIEWS, *, camera=None, color_by: str = "displacement",
                 color_range: tuple[float, float] | None = None, force_range: tuple[float, float] | None = None,
                 forces: str = "above_mean", height: float | None = None):
        unknown = set(views) - set(FRAME_VIEWS)
        if unknown:
            raise ValueError(f"unknown views {sorted(unknown)}; choose from {FRAME_VIEWS}")
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        self.out_dir = Path(out_dir)
        self.every = int(every)
        self.resolution = (int(resolution[0]), int(resolution[1]))
        self.views = tuple(views)
        self.camera = camera
        self.color_by = color_by
        self.color_range = None if color_range is None else (float(color_range[0]), float(color_range[1]))
        self.force_range = None if force_range is None else (float(force_range[0]), float(force_range[1]))
        if forces not in ("all", "above_mean"):
            raise ValueError(f"forces must be 'all' or 'above_mean', got {forces!r}")
        self.forces = forces
        self.height = height
        self.paths: dict[str, list[Path]] = {view: [] for view in self.views}
        self._renderer = None
        self._side_camera = None
        self._last_step: int | None = None

    def write(self, frame: Frame) -> list[Path]:
        """Render and save `frame` if it is due; return the PNG paths written (possibly none)."""
        if self._last_step is not None and frame.step < self._last_step + self.every:
            return []
        from tdem.viz.render import Renderer, save_png

        if self._renderer is None:
            self._renderer = Renderer(*self.resolution)
        if self.camera is None or self._side_camera is None:
            height = max(specimen_extent(frame), self.height or 0.0)
            perspective, side = frame_cameras(frame.specimen_radius, height, self.resolution)
            self.camera = self.camera or perspective
            self._side_camera = self._side_camera or side
        if self.force_range is None:  # fixed once, so that later frames compare with the first
            self.force_range = (0.0, float(np.max(frame.contact_force, initial=0.0)) or 1.0)
        written = []
        for view in self.views:
            if view == "cutaway":
                image = self._renderer.render_cutaway(frame, self.camera, color_by=self.color_by,
                                                      value_range=self.color_range)
            elif view == "forces":
                image = self._renderer.render_forces(frame, self.camera, force_range=self.force_range,
                                                     strong_only=self.forces == "above_mean")
            else:
                image = self._renderer.render_forces(frame, self._side_camera, slab_half_width=SLICE_HALF_WIDTH,
                                                     force_range=self.force_range)
            path = save_png(frame_path(self.out_dir, view, frame.step), image)
            self.paths[view].append(path)
            written.append(path)
        self._last_step = frame.step
        return written

    def close(self) -> None:
        """Nothing to flush (each PNG is complete when written); present for the sink interface."""


# ----------------------------------------------------------------------------- animation, offline render

def has_ffmpeg() -> bool:
    """Whether MP4 can be written: the optional imageio-ffmpeg (`pip install tdem[video]`) imports."""
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return False
    return True


def assemble_animation(png_paths: Sequence[str | Path], out_path: str | Path, fps: float = 10.0) -> Path:
    """Join PNG frames into an animation at `fps` frames per second; return the file written.

    The format follows `out_path`'s suffix: ".gif" (Pillow, always available)
    or ".mp4" (H.264 in yuv420p, which most players read; needs the optional
    imageio-ffmpeg, and without it a warning is issued and a GIF is written
    next to `out_path` instead). An MP4 keeps the frames' size: an odd width
    or height is padded by one white pixel (H.264 needs even sides) rather
    than the frames being rescaled.
    """
    import imageio.v3 as iio

    if not png_paths:
        raise ValueError("assemble_animation needs at least one frame")
    out_path = Path(out_path)
    if out_path.suffix.lower() == ".mp4" and not has_ffmpeg():
        warnings.warn(f"imageio-ffmpeg is not installed; writing {out_path.with_suffix('.gif')} instead of "
                      f"{out_path}", RuntimeWarning, stacklevel=2)
        out_path = out_path.with_suffix(".gif")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    frames = np.stack([iio.imread(p)[..., :3] for p in png_paths])
    if out_path.suffix.lower() == ".mp4":
        _, height, width, _ = frames.shape
        frames = np.pad(frames, ((0, 0), (0, height % 2), (0, width % 2), (0, 0)), constant_values=255)
        # macro_block_size=2: imageio-ffmpeg would otherwise rescale to a multiple of 16 px.
        iio.imwrite(out_path, frames, plugin="FFMPEG", fps=fps, codec="libx264", pixelformat="yuv420p",
                    macro_block_size=2)
    else:
        # Pillow takes the per-frame duration in milliseconds; loop=0 repeats forever.
        iio.imwrite(out_path, frames, extension=".gif", plugin="pillow", duration=1000.0 / fps, loop=0)
    return out_path


@dataclasses.dataclass
class RenderOutput:
    """Files written by `render_run`: PNGs per view, in step order, and one animation per view."""

    frames: dict[str, list[Path]]
    animations: dict[str, Path]


FORCE_RANGE_STRESS_FACTOR = 4.0
"""Default top of the force range, in units of sigma d^2 (`force_range_for_stress`)."""


def force_range_for_stress(stress: float, mean_diameter: float) -> tuple[float, float]:
    """The default force range of a run [N]: 0 to 4 sigma d^2.

    sigma [Pa] is the largest vertical stress the run's stages apply, d [m] the
    mean ball diameter. A packing's mean contact normal force is about
    pi d^2 p / (Z (1 - n)) (p the mean stress, Z the coordination number, n
    the porosity), of order sigma d^2; in the quick case it is 0.5 sigma d^2
    after consolidation and 0.6 to 0.9 sigma d^2 through shear, where the
    99th percentile grows from 2.4 sigma d^2 at 4 % strain to 3.9 at 20 %.
    So the top of the range is where the strongest 1 % of contacts of the
    sheared specimen lie, and the weak forces of the earlier stages read as
    weak. Fixed before the run starts, so every live frame of a run uses it.
    """
    top = FORCE_RANGE_STRESS_FACTOR * float(stress) * float(mean_diameter) ** 2
    return (0.0, top) if top > 0 else (0.0, 1.0)


def config_force_range(config, mean_diameter: float) -> tuple[float, float]:
    """`viz.force_range` when set, else `force_range_for_stress` at the config's largest stage stress [N]."""
    lo, hi = config.viz.force_range
    if hi > lo:
        return float(lo), float(hi)
    stress = max((float(getattr(stage, "stress", 0.0) or 0.0) for stage in config.stages), default=0.0)
    return force_range_for_stress(stress, mean_diameter)


def stored_force_range(results_path: str | Path) -> tuple[float, float] | None:
    """The force range live frames of this run used (`config_force_range` of the config stored in
    results.h5, with the mean diameter of its last snapshot); None without a readable config."""
    import h5py

    from tdem import config as schema

    with h5py.File(results_path, "r", locking=False) as h5:
        text = h5.attrs.get("config")
        steps = snapshot_steps(h5)
        if text is None or not steps:
            return None
        radius = np.asarray(h5["snapshots"][str(steps[-1])]["radius"][()], dtype=np.float64)
    try:
        cfg = schema.load_text(_text(text))
    except Exception:  # noqa: BLE001 - an old or foreign config: fall back to the data
        return None
    return config_force_range(cfg, 2.0 * float(radius.mean())) if radius.size else None


def value_ranges(results_path: str | Path, color_by: str) -> tuple[tuple[float, float], tuple[float, float]]:
    """(particle range [SI], force range [N]) over every snapshot: 0 to the largest value of the run.

    One range for all frames, so a colour means the same value throughout an animation.
    """
    from tdem.viz.render import particle_values

    top, force = 0.0, 0.0
    for frame in iter_snapshot_frames(results_path):
        values = particle_values(frame, color_by)
        top = max(top, float(values.max(initial=0.0)))
        force = max(force, float(frame.contact_force.max(initial=0.0)))
    low = 0.0
    if color_by == "radius":  # radii do not start at 0: the run's smallest to its largest
        low = min(float(particle_values(f, color_by).min(initial=top)) for f in iter_snapshot_frames(results_path))
    return (low, top if top > low else low + 1e-12), (0.0, force if force > 0 else 1.0)


def render_run(run_dir: str | Path, *, views: Sequence[str] = FRAME_VIEWS, resolution: tuple[int, int] = (1280, 720),
               animate: bool = True, fps: float = 10.0, color_by: str = "displacement",
               color_range: tuple[float, float] | None = None, forces: str = "above_mean",
               force_range: tuple[float, float] | None = None) -> RenderOutput:
    """Render every snapshot of `run_dir/results.h5` to `run_dir/frames/<view>_<step:09d>.png`.

    One camera frames the tallest specimen over all snapshots, and one colour
    range (`color_range`, default `value_ranges` over the run) and one force
    range serve every frame, so the frames line up and compare. The force
    range is `force_range`, else the one the run's live frames used
    (`stored_force_range`: viz.force_range or 4 sigma d^2), else 0 to the
    run's largest force. With `animate`, each view's frames are joined into
    `run_dir/<view>.mp4` when imageio-ffmpeg is installed, else
    `run_dir/<view>.gif`.
    """
    import h5py

    run_dir = Path(run_dir)
    results = run_dir / "results.h5"
    with h5py.File(results, "r", locking=False) as h5:  # a running job can be rendered too
        steps = snapshot_steps(h5)
        if not steps:
            raise ValueError(f"{results} has no /snapshots")
        radius = max(float(h5["snapshots"][str(s)].attrs["specimen_radius"]) for s in steps)
    height = max(specimen_extent(frame) for frame in iter_snapshot_frames(results))
    camera, _ = frame_cameras(radius, height, resolution)
    particle_range, largest_force = value_ranges(results, color_by)
    force_range = force_range or stored_force_range(results) or largest_force
    # every=1: each stored snapshot is wanted, whatever the spacing of their steps.
    writer = FrameWriter(run_dir, every=1, resolution=resolution, views=views, camera=camera, color_by=color_by,
                         color_range=color_range or particle_range, force_range=force_range, forces=forces,
                         height=height)
    for frame in iter_snapshot_frames(results):
        writer.write(frame)
    animations = {}
    if animate:
        suffix = ".mp4" if has_ffmpeg() else ".gif"
        for view, paths in writer.paths.items():
            animations[view] = assemble_animation(paths, run_dir / f"{view}{suffix}", fps)
    return RenderOutput(frames=writer.paths, animations=animations)
