"""`RerunLogger`: a sink that logs `Frame`s to a Rerun recording (rerun-sdk 0.41).

Three modes, each also keeping the recording in a file:

- "save": write `run_dir/tdem.rrd` only (headless runs).
- "serve": host a gRPC server in this process (`GrpcServerSink`) that a viewer
  can attach to at any time, and also write the file; never blocks.
- "connect": stream to an already running viewer at `url` and also write the
  file. The viewer is probed first with an HTTP/2 connection preface (a gRPC
  server answers with its SETTINGS frame at once): `connect_grpc` with nothing
  listening eventually blocks the logging thread (pitfall P1), and a socket
  that accepts but never answers blocks `disconnect` and interpreter exit for
  ever. If nothing answers, the logger warns and only writes the file. (A
  viewer that goes away mid-run can still stall closing; the run's sinks close
  in bounded time, tdem.lifecycle.sinks.GuardedSink.)
- a "serve" port already in use is found by binding it first: one warning,
  the file only.

Each logger owns its own `rr.RecordingStream`, so several can coexist (tests)
and the global Rerun state is left alone. `rerun` is imported only when a
logger is created, so `import tdem` does not pay for it.
"""

from __future__ import annotations

import socket
import urllib.parse
import warnings
from pathlib import Path

import numpy as np

from tdem.config import FORCE_SELECTIONS, LIVE_COLORS, RERUN_MODES, RERUN_SERVE_PORT
from tdem.viz.frame import Frame, cap_plates, ring_outlines
from tdem.viz.render import Camera, colormap

MODES = RERUN_MODES[1:]  # "none" is no logger
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"  # where a viewer started with `rerun` listens

# The series, grouped by unit into one plot each: (entity folder, view title, [(name, label, scale)]).
# `scale` turns the stored SI value into the plotted unit.
PLOT_GROUPS = (
    ("stress_kPa", "stress [kPa]", (("vertical_stress", "sigma_v (top cap)", 1e-3),
                                     ("shear_stress", "tau (bottom cap)", 1e-3),
                                     ("sigma_1", "sigma_1 (spheres)", 1e-3),
                                     ("sigma_3", "sigma_3 (spheres)", 1e-3))),
    ("ratio", "ratios [-]", (("stress_ratio", "tau / sigma_v", 1.0), ("porosity", "porosity", 1.0))),
    ("strain_pct", "strain [%]", (("shear_strain", "gamma", 100.0),
                                  ("volumetric_strain", "eps_v (contraction +)", 100.0))),
    ("angle_deg", "angles from vertical [deg]", (("psi_deg", "psi (stress)", 1.0),
                                                 ("xi_deg", "xi (strain increment)", 1.0))),
    ("coordination", "contacts per ball [-]", (("coordination_number", "coordination number", 1.0),)),
)
# The shear_strain timeline counts in units of 0.01 % (timelines are integers): 1500 = 15 %.
STRAIN_TIMELINE_UNIT = 1.0e-4
_SERIES_COLORS = [(214, 39, 40), (31, 119, 180), (44, 160, 44), (148, 103, 189)]

_STAGE_PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40),
                  (148, 103, 189), (140, 86, 75), (227, 119, 194), (127, 127, 127)]
_RING_COLOR = (150, 150, 150)
_CAP_COLOR = (105, 120, 150, 110)  # translucent steel blue-grey plates (RGBA), as in the PNG frames
_GRIP_COLOR = (70, 82, 108)  # the caps' grips, opaque and darker


_HTTP2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"


def _port_open(host: str, port: int, timeout_s: float) -> str | None:
    """None if a gRPC (HTTP/2) server at host:port answers within `timeout_s` [s], else why not.

    A TCP connect alone is not enough: a listener that accepts and never
    answers would later hang the recording stream's shutdown.
    """
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as conn:
            conn.settimeout(timeout_s)
            conn.sendall(_HTTP2_PREFACE)
            reply = conn.recv(9)
    except socket.timeout:
        return f"connected, but no answer within {timeout_s:g} s"
    except OSError as error:
        return str(error) or type(error).__name__
    if len(reply) < 4 or reply[3] != 0x04:  # an HTTP/2 frame header whose type is SETTINGS
        return "it does not speak gRPC (HTTP/2)"
    return None


def port_in_use(port: int, host: str = "127.0.0.1") -> str | None:
    """None if `port` can be bound on `host`, else the error text."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((host, port))
        except OSError as error:
            return str(error) or type(error).__name__
    return None


def _polar_curve(bin_deg: np.ndarray, value: np.ndarray) -> np.ndarray:
    """Closed polar curve (2B + 1, 2) float32 of a [0, 180) rose mirrored to 360 deg, radius value / max.

    Spatial2DView's y axis points down (pitfall P3), so y = -r sin(theta) keeps
    90 deg (vertical contact normals) at the top.
    """
    peak = float(np.max(value)) if value.size and np.max(value) > 0 else 1.0
    theta = np.radians(np.concatenate([bin_deg, bin_deg + 180.0, bin_deg[:1]]))
    r = np.concatenate([value, value, value[:1]]) / peak
    return np.stack([r * np.cos(theta), -r * np.sin(theta)], axis=1).astype(np.float32)


class RerunLogger:
    """Log `Frame`s to Rerun on the timelines "step" (sequence) and "sim_time" (duration [s]).

    Entities: `/world/particles` (Points3D), `/world/rings` (closed LineStrips3D
    outlines), `/world/caps` (two translucent Cylinders3D plates outside the
    specimen, the bottom one offset by the shear), `/world/grips` (Points3D,
    the caps' glued balls or ridge pebbles, logged only when there are any),
    `/world/forces` (LineStrips3D, one strip per contact, radius and colour by
    force over a fixed `force_range`), `/rose/force/bar` and
    `/rose/density/bar` (BarChart over bin centres [deg]), `/rose/polar/force`
    (LineStrips2D) and `/plots/<name>` (Scalars) for each `Frame.scalars` entry.

    Args:
        run_dir: the recording is written to `run_dir/tdem.rrd` in every mode.
        mode: "save", "serve" or "connect" (see the module docstring).
        url: viewer URL for "connect" (default `DEFAULT_URL`).
        port: gRPC port for "serve".
        color_by: particle colours from "displacement" or "velocity" magnitude
            (viridis over `color_range` [m or m/s], which a run sets to its frames'
            fixed range; without one, each frame's own) or one colour per "stage".
        forces: "all" contacts, only those "above_mean" force, or "none".
        force_range: (lo, hi) [N] of the force network's colours and radii, the
            same for every frame (the run's `viz.force_range` or its default);
            None: fixed at the first frame logged from its largest force.
        specimen_radius, specimen_height: [m] frame the default 3D view; when
            omitted, the first logged frame supplies them.
        connect_timeout_s: TCP probe timeout for "connect" [s].
        recording_id: Rerun recording id (default: a random one).

    Attributes:
        path: the .rrd file written.
        url: the URL a viewer connects to ("serve"), the viewer streamed to
            ("connect" with a viewer found), else None.
        mode: the mode in effect ("save" after a failed "connect").
    """

    def __init__(self, run_dir: str | Path, *, mode: str = "save", url: str | None = None, port: int = RERUN_SERVE_PORT,
                 color_by: str = "displacement", forces: str = "all", specimen_radius: float | None = None,
                 specimen_height: float | None = None, connect_timeout_s: float = 1.0,
                 recording_id: str | None = None, application_id: str = "tdem", filename: str = "tdem.rrd",
                 close_timeout_s: float = 3.0, serve_linger_s: float = 0.0,
                 color_range: tuple[float, float] | None = None,
                 force_range: tuple[float, float] | None = None):
        import rerun as rr

        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if color_by not in LIVE_COLORS:
            raise ValueError(f"color_by must be one of {LIVE_COLORS}, got {color_by!r}")
        if forces not in FORCE_SELECTIONS:
            raise ValueError(f"forces must be one of {FORCE_SELECTIONS}, got {forces!r}")
        self._rr = rr
        self.color_by = color_by
        self.forces = forces
        self.path = Path(run_dir) / filename
        self.close_timeout_s = close_timeout_s
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.url: str | None = None
        self.mode = mode
        self._has_eye = specimen_radius is not None and specimen_height is not None
        self._radii_count: int | None = None
        self._series_logged: set[str] = set()
        self._stage_colors: dict[str, tuple[int, int, int]] = {}
        self._static_logged = False
        self._in_shear = False
        self._frame_size = (specimen_radius, specimen_height) if self._has_eye else None
        self.color_range = color_range
        self.force_range = None if force_range is None else (float(force_range[0]), float(force_range[1]))
        self.linger_s = 0.0  # set below for a live server: how long it stays up after the run [s]

        self._rec = rr.RecordingStream(application_id, recording_id=recording_id)
        blueprint = self._blueprint(specimen_radius, specimen_height)
        file_sink = rr.FileSink(self.path)
        busy = port_in_use(port) if mode == "serve" else None
        if busy is not None:
            warnings.warn(f"rerun serve: port {port} on 127.0.0.1 is in use ({busy}); logging to {self.path} only",
                          RuntimeWarning, stacklevel=2)
            self._rec.set_sinks(file_sink, default_blueprint=blueprint)
            self.mode = "save"
        elif mode == "serve":
            server = rr.GrpcServerSink(bind_ip="127.0.0.1", port=port, server_memory_limit="1GiB")
            self._rec.set_sinks(server, file_sink, default_blueprint=blueprint)
            self.url = server.uri
            self.linger_s = float(serve_linger_s)
            print(f"rerun: serving the live recording at {self.url}; watch it on this machine with: "
                  f"rerun {self.url}", flush=True)
        elif mode == "connect":
            target = url or DEFAULT_URL
            parts = urllib.parse.urlsplit(target)
            host, target_port = parts.hostname or "127.0.0.1", parts.port or 9876
            error = _port_open(host, target_port, connect_timeout_s)
            if error is None:
                self._rec.set_sinks(rr.GrpcSink(target), file_sink, default_blueprint=blueprint)
                self.url = target
            else:
                warnings.warn(f"no Rerun viewer answers at {target} ({error}); logging to {self.path} only "
                              "(start one with `rerun`, or use --rerun serve)", RuntimeWarning, stacklevel=2)
                self._rec.set_sinks(file_sink, default_blueprint=blueprint)
                self.mode = "save"
        else:
            self._rec.set_sinks(file_sink, default_blueprint=blueprint)

    def _blueprint(self, specimen_radius: float | None, specimen_height: float | None, *,
                   timeline: str = "step"):
        """3D view, one time-series plot per unit, roses, legend; opens on `timeline` at its latest time."""
        import rerun.blueprint as rrb

        eye = None
        if specimen_radius is not None and specimen_height is not None:
            # The same viewpoint as the PNG frames, so the two agree.
            camera = Camera.for_specimen(specimen_radius, specimen_height)
            eye = rrb.EyeControls3D(position=camera.eye, look_target=camera.look_at, eye_up=(0.0, 0.0, 1.0))
        # Without an explicit view range the time series shows only the latest ~1000 steps (pitfall P2).
        full_history = rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(),
                                                             end=rrb.TimeRangeBoundary.cursor_relative()))
        x_name = "shear strain [0.01 %]" if timeline == "shear_strain" else timeline
        plots = [rrb.TimeSeriesView(origin=f"/plots/{folder}", name=f"{title} vs {x_name}", axis_x=full_history)
                 for folder, title, _ in PLOT_GROUPS]
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.Spatial3DView(origin="/world", name="specimen (particles, rings, caps and grips, forces)",
                                      background=[255, 255, 255], eye_controls=eye),
                    rrb.TextDocumentView(origin="/legend", name="legend"),
                    row_shares=[6, 1],
                ),
                rrb.Vertical(
                    rrb.Grid(*plots, grid_columns=2),
                    rrb.Horizontal(
                        rrb.BarChartView(origin="/rose/force/bar",
                                         name="mean normal force [N] per 10-deg bin of contact angle"),
                        rrb.BarChartView(origin="/rose/density/bar",
                                         name="contacts [%] per 10-deg bin of contact angle"),
                        rrb.Spatial2DView(origin="/rose/polar", name="force rose, x-z plane (90 deg = vertical)"),
                    ),
                    row_shares=[3, 2],
                ),
                column_shares=[1, 1],
            ),
            rrb.TimePanel(timeline=timeline, play_state="following"),
            collapse_panels=True,
        )

    def _particle_colors(self, frame: Frame) -> np.ndarray:
        """(N, 3) uint8 colours by the configured quantity."""
        if self.color_by == "stage":
            colour = self._stage_colors.setdefault(
                frame.stage, _STAGE_PALETTE[len(self._stage_colors) % len(_STAGE_PALETTE)])
            return np.tile(np.asarray(colour, dtype=np.uint8), (frame.particle_count, 1))
        lo, hi = self._value_range(frame)
        return colormap(self._values(frame), lo, hi)

    def _values(self, frame: Frame) -> np.ndarray:
        vector = frame.displacement if self.color_by == "displacement" else frame.velocity
        return np.linalg.norm(vector, axis=1)

    def _value_range(self, frame: Frame) -> tuple[float, float]:
        if self.color_range is not None and self.color_range[1] > self.color_range[0]:
            return self.color_range
        values = self._values(frame)
        return (0.0, float(values.max())) if values.size else (0.0, 1.0)

    def _set_times(self, step: int, time: float, stage: str, shear_strain: float | None) -> None:
        rec = self._rec
        rec.set_time("step", sequence=int(step))
        rec.set_time("sim_time", duration=float(time))
        if stage == "shear" and shear_strain is not None and np.isfinite(shear_strain):
            if not self._in_shear and self._frame_size is not None:
                # From now on the plots read against shear strain; a saved file opens that way too.
                rec.send_blueprint(self._blueprint(*self._frame_size, timeline="shear_strain"))
            self._in_shear = True
            rec.set_time("shear_strain", sequence=int(round(shear_strain / STRAIN_TIMELINE_UNIT)))
        else:
            rec.disable_timeline("shear_strain")

    def log_series(self, step: int, time: float, stage: str, values: dict[str, float]) -> None:
        """Log the series of one record (cheap: a few scalars) under /plots/<unit>/<name>."""
        rr, rec = self._rr, self._rec
        self._set_times(step, time, stage, values.get("shear_strain"))
        for folder, _, series in PLOT_GROUPS:
            for k, (name, label, scale) in enumerate(series):
                value = values.get(name)
                if value is None or not np.isfinite(value):
                    continue
                entity = f"/plots/{folder}/{name}"
                if entity not in self._series_logged:
                    rec.log(entity, rr.SeriesLines(names=label, widths=2, colors=_SERIES_COLORS[k]), static=True)
                    self._series_logged.add(entity)
                rec.log(entity, rr.Scalars(float(value) * scale))

    def log(self, frame: Frame, *, series: bool = True) -> None:
        """Log one frame (3-D scene, roses, legend and, with `series`, its scalars) at its step and time."""
        rr, rec = self._rr, self._rec
        self._frame_size = (frame.specimen_radius, max(frame.specimen_height, 1e-9))
        if not self._has_eye:
            rec.send_blueprint(self._blueprint(*self._frame_size))
            self._has_eye = True
        if not self._static_logged:
            self._log_static()
        # Radii are static (logged once) and combine with the positions logged each frame;
        # they are re-logged only if the particle count changes.
        if self._radii_count != frame.particle_count:
            rec.log("/world/particles", rr.Points3D.from_fields(radii=frame.radius.astype(np.float32)), static=True)
            self._radii_count = frame.particle_count

        self._set_times(frame.step, frame.time, frame.stage, frame.scalars.get("shear_strain"))
        rec.log("/world/particles", rr.Points3D(frame.position.astype(np.float32),
                                                colors=self._particle_colors(frame)))
        line_radius = 0.004 * frame.specimen_radius
        if frame.ring_position.shape[0]:
            rec.log("/world/rings", rr.LineStrips3D(ring_outlines(frame).astype(np.float32),
                                                    radii=line_radius, colors=_RING_COLOR))
        if not frame.periodic:
            plates = cap_plates(frame)
            rec.log("/world/caps", rr.Cylinders3D(
                centers=np.array([p.center for p in plates], np.float32), radii=[p.radius for p in plates],
                lengths=[p.thickness for p in plates], colors=_CAP_COLOR,
                fill_mode=rr.components.FillMode.TransparentFillMajorWireframe, labels=["bottom cap", "top cap"]))
        if frame.grip_count:
            rec.log("/world/grips", rr.Points3D(frame.grip_position.astype(np.float32),
                                                radii=frame.grip_radius.astype(np.float32), colors=_GRIP_COLOR))
        force_range = self._log_forces(frame)
        if frame.rose_bin_deg.shape[0]:
            rec.log("/rose/force/bar", rr.BarChart(frame.rose_mean_force, abscissa=frame.rose_bin_deg,
                                                   color=[200, 90, 30]))
            rec.log("/rose/density/bar", rr.BarChart(100.0 * frame.rose_density, abscissa=frame.rose_bin_deg,
                                                     color=[60, 110, 190]))
            rec.log("/rose/polar/force", rr.LineStrips2D(
                [_polar_curve(frame.rose_bin_deg, frame.rose_mean_force)], radii=0.01, colors=[200, 90, 30]))
        rec.log("/legend", rr.TextDocument(self._legend(frame, force_range), media_type="text/markdown"))
        if series:
            self.log_series(frame.step, frame.time, frame.stage, frame.scalars)

    def _log_static(self) -> None:
        """The polar rose's reference circle, axes and angle labels (every 30 deg; 90 = vertical)."""
        rr, rec = self._rr, self._rec
        ring = np.linspace(0.0, 2.0 * np.pi, 65)
        rec.log("/rose/polar/reference", rr.LineStrips2D(
            [np.stack([np.cos(ring), -np.sin(ring)], axis=1), [[-1.0, 0.0], [1.0, 0.0]], [[0.0, -1.0], [0.0, 1.0]]],
            radii=0.004, colors=[200, 200, 200]), static=True)
        angles = np.arange(0, 360, 30)
        theta = np.radians(angles)
        rec.log("/rose/polar/angles", rr.Points2D(
            np.stack([1.12 * np.cos(theta), -1.12 * np.sin(theta)], axis=1), radii=0.01, colors=[120, 120, 120],
            labels=[f"{a} deg" for a in angles], show_labels=True), static=True)
        self._static_logged = True

    def _legend(self, frame: Frame, force_range: tuple[float, float] | None) -> str:
        if self.color_by == "stage":
            particles = "one colour per stage: " + ", ".join(self._stage_colors)
        else:
            lo, hi = self._value_range(frame)
            unit, scale = ("mm", 1e3) if self.color_by == "displacement" else ("mm/s", 1e3)
            particles = (f"|{self.color_by}| {lo * scale:.3g} to {hi * scale:.3g} {unit} "
                         "(viridis: dark purple low, yellow high)")
        text = f"**particles**: {particles}"
        if force_range is not None:
            text += (f"  \n**forces** ({self.forces.replace('_', ' ')}): normal force {force_range[0]:.3g} to "
                     f"{force_range[1]:.3g} N (width and colour: grey weak, dark red strong)")
        values = frame.scalars
        if "shear_strain" in values and frame.stage == "shear":
            text += (f"  \n**{frame.stage}**, step {frame.step}: gamma {100 * values['shear_strain']:.2f} %, "
                     f"tau/sigma_v {values.get('stress_ratio', float('nan')):.3f}")
        return text

    def _log_forces(self, frame: Frame) -> tuple[float, float] | None:
        """Contact segments coloured over `force_range`, radius 0.05 x median particle radius x force /
        (top of the range / 5) (0.3 to 3 x) [m].

        Thin enough that the balls stay readable; colour and radius mean the
        same force in every frame. Returns the range [N] (None when not logged).
        """
        from tdem.viz.render import FORCE_RANGE_MEANS

        rr = self._rr
        force = frame.contact_force
        if self.forces == "none":
            return None
        if self.force_range is None:  # fixed once, so that later frames compare with the first
            self.force_range = (0.0, float(np.max(force, initial=0.0)) or 1.0)
        lo, hi = self.force_range
        mean = float(np.mean(force)) if force.size and np.mean(force) > 0 else 1.0
        keep = force > mean if self.forces == "above_mean" else np.ones(force.shape, dtype=bool)
        base = 0.05 * float(np.median(frame.radius)) if frame.particle_count else 1e-4
        reference = hi / FORCE_RANGE_MEANS
        self._rec.log("/world/forces", rr.LineStrips3D(
            frame.contact_segments[keep].astype(np.float32),
            radii=(base * np.clip(force[keep] / reference, 0.3, 3.0)).astype(np.float32),
            colors=colormap(force[keep], lo, hi, name="force")))
        return lo, hi

    def flush(self) -> None:
        """Everything logged so far to the file and the server (a lingering ``serve`` calls this)."""
        self._rec.flush(timeout_sec=self.close_timeout_s)

    def close(self) -> None:
        """Flush everything to the file (and viewer) and end the recording; stops a "serve" server."""
        # A finite timeout: a viewer that vanished must not hang the end of a run (pitfall P1).
        self._rec.flush(timeout_sec=self.close_timeout_s)
        self._rec.disconnect()

    def __enter__(self) -> RerunLogger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
