"""PNG frame sink, offline rendering of `results.h5` snapshots, and animations.

`FrameWriter` renders frames during a run; `render_run` (behind `tdem render
RUN_DIR`) renders the snapshots stored in a finished run's `results.h5`.
File names are `<view>_<step:09d>.png` under `<dir>/frames/`, so they sort by
step.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from tdem import analysis
from tdem.viz.frame import Frame

VIEWS = ("cutaway", "forces", "slice")
SLICE_HALF_WIDTH = 0.002  # [m] the paper's Fig. 11 slab, y = -2 to 2 mm


def rose_diagram(normal: np.ndarray, normal_force: np.ndarray, bin_width_deg: float = 10.0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contact-normal rose in the x-z plane as the three `Frame` arrays.

    A thin adapter over `tdem.analysis.rose_diagram` (projection on the x-z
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
    Missing velocity or displacement datasets read as zeros, missing ring or
    contact datasets as empty.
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
    return Frame(
        step=step, time=float(attrs["time"]), stage=_text(attrs["stage"]),
        position=position, radius=np.asarray(group["radius"][()], dtype=np.float64),
        displacement=displacement, velocity=velocity,
        contact_segments=np.stack([position[pairs[:, 0]], position[pairs[:, 1]]], axis=1),
        contact_force=normal_force,
        ring_position=_dataset(group, "ring_position", (3,)),
        ring_inner_radius=float(attrs["ring_inner_radius"]), ring_height=float(attrs["ring_height"]),
        cap_top_z=float(attrs["cap_top_z"]), cap_bottom_position=np.asarray(attrs["cap_bottom_position"]),
        specimen_radius=float(attrs["specimen_radius"]),
        scalars=_series_scalars(h5, step),
        rose_bin_deg=bin_deg, rose_mean_force=mean_force, rose_density=density,
    )


def iter_snapshot_frames(results_path: str | Path) -> Iterator[Frame]:
    """Yield the `Frame` of every snapshot in `results_path`, in step order."""
    import h5py

    with h5py.File(results_path, "r", locking=False) as h5:
        for step in snapshot_steps(h5):
            yield frame_from_snapshot(h5, step)


# ----------------------------------------------------------------------------- PNG sink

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
        force_range: (lo, hi) [N] of the force colour bar; None: each frame's.
        forces: "above_mean" (the strong chains) or "all" contacts in the force view.
    """

    def __init__(self, out_dir: str | Path, every: int = 1, resolution: tuple[int, int] = (1280, 720),
                 views: Sequence[str] = VIEWS, *, camera=None, color_by: str = "displacement",
                 color_range: tuple[float, float] | None = None, force_range: tuple[float, float] | None = None,
                 forces: str = "above_mean"):
        unknown = set(views) - set(VIEWS)
        if unknown:
            raise ValueError(f"unknown views {sorted(unknown)}; choose from {VIEWS}")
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
        self.paths: dict[str, list[Path]] = {view: [] for view in self.views}
        self._renderer = None
        self._side_camera = None
        self._last_step: int | None = None

    def write(self, frame: Frame) -> list[Path]:
        """Render and save `frame` if it is due; return the PNG paths written (possibly none)."""
        if self._last_step is not None and frame.step < self._last_step + self.every:
            return []
        from tdem.viz.render import Camera, Renderer, save_png

        if self._renderer is None:
            self._renderer = Renderer(*self.resolution)
        if self.camera is None:
            self.camera = Camera.for_specimen(frame.specimen_radius, max(frame.specimen_height, 1e-9),
                                              resolution=self.resolution)
        if self._side_camera is None:
            # Room for the bottom cap's travel (40 % of a specimen height each way).
            self._side_camera = Camera.for_specimen(frame.specimen_radius + 0.4 * frame.specimen_height,
                                                    max(frame.specimen_height, 1e-9),
                                                    resolution=self.resolution, azimuth_deg=-90.0,
                                                    elevation_deg=0.0, orthographic=True)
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

def _has_ffmpeg() -> bool:
    return importlib.util.find_spec("imageio_ffmpeg") is not None


def assemble_animation(png_paths: Sequence[str | Path], out_path: str | Path, fps: float = 10.0) -> Path:
    """Join PNG frames into an animation at `fps` frames per second; return the file written.

    The format follows `out_path`'s suffix: ".gif" (Pillow, always available)
    or ".mp4" (needs the optional imageio-ffmpeg; without it a warning is
    issued and a GIF is written next to `out_path` instead).
    """
    import imageio.v3 as iio

    if not png_paths:
        raise ValueError("assemble_animation needs at least one frame")
    out_path = Path(out_path)
    if out_path.suffix.lower() == ".mp4" and not _has_ffmpeg():
        warnings.warn(f"imageio-ffmpeg is not installed; writing {out_path.with_suffix('.gif')} instead of "
                      f"{out_path}", RuntimeWarning, stacklevel=2)
        out_path = out_path.with_suffix(".gif")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    frames = np.stack([iio.imread(p)[..., :3] for p in png_paths])
    if out_path.suffix.lower() == ".mp4":
        iio.imwrite(out_path, frames, plugin="FFMPEG", fps=fps)
    else:
        # Pillow takes the per-frame duration in milliseconds; loop=0 repeats forever.
        iio.imwrite(out_path, frames, extension=".gif", plugin="pillow", duration=1000.0 / fps, loop=0)
    return out_path


@dataclasses.dataclass
class RenderOutput:
    """Files written by `render_run`: PNGs per view, in step order, and one animation per view."""

    frames: dict[str, list[Path]]
    animations: dict[str, Path]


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


def render_run(run_dir: str | Path, *, views: Sequence[str] = VIEWS, resolution: tuple[int, int] = (1280, 720),
               animate: bool = True, fps: float = 10.0, color_by: str = "displacement",
               color_range: tuple[float, float] | None = None, forces: str = "above_mean") -> RenderOutput:
    """Render every snapshot of `run_dir/results.h5` to `run_dir/frames/<view>_<step:09d>.png`.

    One camera frames the tallest specimen over all snapshots, and one colour
    range (`color_range`, default `value_ranges` over the run) and one force
    range serve every frame, so the frames line up and compare. With
    `animate`, each view's frames are joined into `run_dir/<view>.mp4` when
    imageio-ffmpeg is installed, else `run_dir/<view>.gif`.
    """
    import h5py

    from tdem.viz.render import Camera

    run_dir = Path(run_dir)
    results = run_dir / "results.h5"
    with h5py.File(results, "r", locking=False) as h5:  # a running job can be rendered too
        steps = snapshot_steps(h5)
        if not steps:
            raise ValueError(f"{results} has no /snapshots")
        attrs = [h5["snapshots"][str(s)].attrs for s in steps]
        radius = max(float(a["specimen_radius"]) for a in attrs)
        height = max(float(a["cap_top_z"]) - float(np.asarray(a["cap_bottom_position"])[2]) for a in attrs)
    camera = Camera.for_specimen(radius, height, resolution=resolution)
    particle_range, force_range = value_ranges(results, color_by)
    # every=1: each stored snapshot is wanted, whatever the spacing of their steps.
    writer = FrameWriter(run_dir, every=1, resolution=resolution, views=views, camera=camera, color_by=color_by,
                         color_range=color_range or particle_range, force_range=force_range, forces=forces)
    for frame in iter_snapshot_frames(results):
        writer.write(frame)
    animations = {}
    if animate:
        suffix = ".mp4" if _has_ffmpeg() else ".gif"
        for view, paths in writer.paths.items():
            animations[view] = assemble_animation(paths, run_dir / f"{view}{suffix}", fps)
    return RenderOutput(frames=writer.paths, animations=animations)
