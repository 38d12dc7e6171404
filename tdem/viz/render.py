"""Headless software renderer in Taichi: shaded spheres and force capsules to PNG.

Needs no display, GPU or system package: Taichi kernels on any arch, then a
PNG written by imageio. One frame is three passes over Taichi ndarrays:

1. spheres are splatted over their exact screen bounding boxes, each pixel
   ray-traced against the sphere for the exact front-surface depth;
2. segments (contact forces, ring and cap outlines) are splatted as
   screen-space capsules whose pixel half-width is given per segment;
3. a deferred pass shades each pixel's nearest primitive (Lambert + ambient +
   Blinn-Phong specular) on a white background, then blends over it the
   nearest translucent cap solid (`CapSolid`, a short vertical cylinder,
   optionally with the cut-away quadrant removed, intersected analytically
   per pixel) where that lies in front of the primitive.

Passes 1 and 2 share one packed int64 z-buffer, `(depth_q << 24) | primitive_id`,
updated with `ti.atomic_min`, so occlusion between spheres and lines is exact and
the result does not depend on thread order. Primitive ids 0..N-1 are spheres,
N.. are segments. Geometry is moved into camera ("view") coordinates on the host
(x right, y up, z forward into the scene), so the kernels only see view space.

Kernels take every input as an ndarray argument and are compiled once for any
particle or segment count; there are no module-level fields.
"""

# No `from __future__ import annotations`: Taichi reads kernel annotations as objects.
import dataclasses
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import taichi as ti

from tdem.solver import runtime
from tdem.viz.camera import COLORMAPS, Camera, colormap, cutaway_mask
from tdem.viz.frame import Frame, cap_plates, ring_outlines
from tdem.viz.raster import (_CAP_COLS, _MAX_PRIMITIVES, RING_COLOR, _clear_kernel, _shade_kernel,
                             _splat_segments_kernel, _splat_spheres_kernel)

# ----------------------------------------------------------------------------- renderer

_COLOR_BY = {
    # name: (value per particle [SI], colour-bar label, factor from SI to the bar's unit)
    "displacement": (lambda f: np.linalg.norm(f.displacement, axis=1), "|displacement| [mm]", 1e3),
    "velocity": (lambda f: np.linalg.norm(f.velocity, axis=1), "|velocity| [mm/s]", 1e3),
    "radius": (lambda f: f.radius, "radius [mm]", 1e3),
}
SLICE_COLOR = (205, 205, 210)  # the slab's particles under its force chains
CAP_PLATE_COLOR = (105, 120, 150)  # steel blue-grey: the cap plates ...
CAP_ALPHA = 0.55  # ... translucent, so the particles behind them stay visible
GRIP_COLOR = (70, 82, 108)  # ... and their grips, opaque and darker (a grip is part of its cap)


@dataclasses.dataclass(frozen=True)
class CapSolid:
    """A vertical disc drawn as a shaded, translucent solid (a cap plate).

    center: (3,) middle of the disc [m]; radius, thickness [m]; color: RGB;
    alpha: opacity in [0, 1]. cut: (sx, sy, axis_x, axis_y) removes the
    quadrant sx (x - axis_x) > 0 and sy (y - axis_y) > 0 (the cut-away's, see
    `cutaway_mask`), leaving the cut faces visible; None keeps the whole disc.
    """

    center: tuple[float, float, float]
    radius: float
    thickness: float
    color: tuple[int, int, int] = (120, 130, 150)
    alpha: float = 0.5
    cut: tuple[float, float, float, float] | None = None


def _cap_rows(caps: Sequence[CapSolid], camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Caps in view space as the shading kernel's (K, _CAP_COLS) float64 rows and (K, 3) uint8 colours."""
    basis = camera.basis()
    rows = np.zeros((len(caps), _CAP_COLS))
    colours = np.zeros((len(caps), 3), dtype=np.uint8)
    for k, cap in enumerate(caps):
        centre = np.asarray(cap.center, float)
        rows[k, 0:3] = camera.to_view(centre)
        rows[k, 3:6] = basis @ [0.0, 0.0, 1.0]
        rows[k, 6], rows[k, 7] = cap.radius, 0.5 * cap.thickness
        if cap.cut is not None:
            sx, sy, ax, ay = cap.cut
            rows[k, 8] = 1.0
            rows[k, 9:12] = basis @ [float(sx), 0.0, 0.0]  # keeps sx (x - ax) <= 0
            rows[k, 12:15] = basis @ [0.0, float(sy), 0.0]  # ... or sy (y - ay) <= 0
            rows[k, 15:18] = camera.to_view([ax, ay, centre[2]])
        rows[k, 18] = float(np.clip(cap.alpha, 0.0, 1.0))
        colours[k] = cap.color
    return np.ascontiguousarray(rows), colours


def particle_values(frame: Frame, color_by: str) -> np.ndarray:
    """(N,) the per-particle quantity `color_by` colours by [SI: m or m/s]."""
    if color_by not in _COLOR_BY:
        raise ValueError(f"color_by must be one of {tuple(_COLOR_BY)}, got {color_by!r}")
    return _COLOR_BY[color_by][0](frame)


def _polyline_segments(polylines: np.ndarray) -> np.ndarray:
    """(K, P, 3) polylines -> (K * (P - 1), 2, 3) float64 segments."""
    return np.stack([polylines[:, :-1], polylines[:, 1:]], axis=2).reshape(-1, 2, 3)


class Renderer:
    """Renders `Frame`s to (height, width, 3) uint8 RGB images at one resolution.

    Holds the z-buffer, a (height, width) int64 Taichi ndarray, and the image, a
    (height, width, 3) uint8 numpy array, so repeated frames allocate nothing
    on the device. Initialises Taichi on the CPU through `tdem.solver.runtime.init`
    if nothing else has yet (the offline `tdem render` path); otherwise it
    uses the arch already chosen.
    """

    def __init__(self, width: int = 1280, height: int = 720):
        if runtime.active_arch() is None:
            runtime.init("cpu")
        self.width = int(width)
        self.height = int(height)
        self._zbuf = ti.ndarray(dtype=ti.i64, shape=(self.height, self.width))
        # The image is a numpy array passed to the shading kernel: on the CPU Taichi writes
        # it in place, which saves the ~17 ms `to_numpy` copy of a 1280x720 ndarray.
        self._image = np.empty((self.height, self.width, 3), dtype=np.uint8)

    @property
    def line_scale(self) -> float:
        """Pixel widths are given for a 720-row image and scaled by this factor."""
        return self.height / 720.0

    def render(self, camera: Camera, *, sphere_center: np.ndarray | None = None,
               sphere_radius: np.ndarray | None = None, sphere_color: np.ndarray | None = None,
               segments: np.ndarray | None = None, segment_half_width_px: np.ndarray | None = None,
               segment_color: np.ndarray | None = None, caps: Sequence[CapSolid] = ()) -> np.ndarray:
        """Draw spheres, capsules and translucent cap solids (world coordinates); return the shaded image.

        Args:
            camera: must have this renderer's width and height.
            sphere_center: (N, 3) float64 [m]; sphere_radius: (N,) float64 [m];
                sphere_color: (N, 3) uint8 RGB.
            segments: (S, 2, 3) float64 end points [m]; segment_half_width_px:
                (S,) float64 half-width [px]; segment_color: (S, 3) uint8 RGB.
            caps: vertical discs (`CapSolid`), shaded and blended with their
                opacity over whatever lies behind them (the nearest one per pixel).

        Returns:
            (height, width, 3) uint8 RGB, no legend.
        """
        if (camera.width, camera.height) != (self.width, self.height):
            raise ValueError(f"camera is {camera.width}x{camera.height}, renderer is {self.width}x{self.height}")
        centre = camera.to_view(np.zeros((0, 3)) if sphere_center is None else sphere_center).reshape(-1, 3)
        n = centre.shape[0]
        radius = np.ascontiguousarray(np.zeros(0) if sphere_radius is None else sphere_radius, dtype=np.float64)
        colour = np.ascontiguousarray(np.zeros((n, 3)) if sphere_color is None else sphere_color, dtype=np.uint8)
        seg = camera.to_view(np.zeros((0, 2, 3)) if segments is None else segments).reshape(-1, 2, 3)
        half_width = np.ascontiguousarray(np.zeros(0) if segment_half_width_px is None else segment_half_width_px,
                                          dtype=np.float64)
        seg_colour = np.ascontiguousarray(np.zeros((seg.shape[0], 3)) if segment_color is None else segment_color,
                                          dtype=np.uint8)
        if radius.shape != (n,) or colour.shape != (n, 3):
            raise ValueError("sphere_radius must be (N,) and sphere_color (N, 3) for (N, 3) sphere_center")
        if half_width.shape != (seg.shape[0],) or seg_colour.shape != (seg.shape[0], 3):
            raise ValueError("segment_half_width_px must be (S,) and segment_color (S, 3) for (S, 2, 3) segments")
        if n + seg.shape[0] >= _MAX_PRIMITIVES:
            raise ValueError(f"at most {_MAX_PRIMITIVES - 1} primitives per image, got {n + seg.shape[0]}")

        # Depth range of everything drawn, so the 39 depth bits span only the scene.
        z_lo = [np.min(centre[:, 2] - radius)] if n else []
        z_hi = [np.max(centre[:, 2] + radius)] if n else []
        if seg.shape[0]:
            z_lo.append(np.min(seg[..., 2]))
            z_hi.append(np.max(seg[..., 2]))
        z_near = float(min(z_lo, default=0.0))
        z_span = max(float(max(z_hi, default=1.0)) - z_near, 1e-12)

        focal, cx, cy, ortho = camera.focal_px, 0.5 * self.width, 0.5 * self.height, int(camera.orthographic)
        centre = np.ascontiguousarray(centre)
        seg = np.ascontiguousarray(seg)
        _clear_kernel(self._zbuf)
        _splat_spheres_kernel(centre, radius, focal, cx, cy, ortho, z_near, z_span, self._zbuf)
        _splat_segments_kernel(seg, half_width, n, focal, cx, cy, ortho, z_near, z_span, self._zbuf)
        cap_rows, cap_colour = _cap_rows(caps, camera)
        _shade_kernel(self._zbuf, centre, radius, colour, seg, half_width, seg_colour, cap_rows, cap_colour,
                      z_near, z_span, focal, cx, cy, ortho, self._image)
        return self._image.copy()

    def _ring_segments(self, frame: Frame, keep: Callable[[np.ndarray], np.ndarray]
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ring outlines as segments, half-widths [px] and colours, filtered by `keep(midpoints)`."""
        seg = _polyline_segments(ring_outlines(frame))
        half_width = np.full(len(seg), max(0.9 * self.line_scale, 0.5))
        colour = np.tile(np.asarray(RING_COLOR, np.uint8), (len(seg), 1))
        mask = keep(seg.mean(axis=1)) if len(seg) else np.zeros(0, bool)
        return seg[mask], half_width[mask], colour[mask]

    def render_cutaway(self, frame: Frame, camera: Camera, *, color_by: str = "displacement",
                       value_range: tuple[float, float] | None = None,
                       axis_xy: tuple[float, float] = (0.0, 0.0), legend: bool = True) -> np.ndarray:
        """Shaded particles with the quadrant facing the camera removed (see `cutaway_mask`).

        Particles are coloured by `color_by` ("displacement" or "velocity"
        magnitude, or "radius") with the viridis map over `value_range` [SI]
        (default: the range over all particles; give one range for every frame
        of an animation so colours mean the same throughout). The caps are
        translucent plates cut the same way, their grips (glued balls or ridge
        pebbles) balls in the caps' colour; rings outside the removed quadrant
        are drawn as outlines; the legend adds the title, the colour bar [mm or
        mm/s], a scale bar and the shear arrow. Returns (height, width, 3) uint8.
        """
        values = particle_values(frame, color_by)
        _, label, unit = _COLOR_BY[color_by]
        lo, hi = value_range if value_range is not None else _data_range(values)
        keep = cutaway_mask(frame.position, camera, axis_xy=axis_xy)
        grips = cutaway_mask(frame.grip_position, camera, axis_xy=axis_xy)
        seg, half_width, seg_colour = self._ring_segments(frame, lambda p: cutaway_mask(p, camera, axis_xy=axis_xy))
        sx, sy = camera.removed_quadrant()
        image = self.render(
            camera, sphere_center=np.concatenate([frame.position[keep], frame.grip_position[grips]]),
            sphere_radius=np.concatenate([frame.radius[keep], frame.grip_radius[grips]]),
            sphere_color=np.concatenate([colormap(values[keep], lo, hi), _grip_colours(int(grips.sum()))]),
            segments=seg, segment_half_width_px=half_width, segment_color=seg_colour,
            caps=cap_solids(frame, cut=(sx, sy, *axis_xy)))
        if legend:
            image = annotate(image, title=frame_title(frame), bar=(lo * unit, hi * unit, label, "viridis"),
                             **_guides(frame, camera))
        return image

    def render_forces(self, frame: Frame, camera: Camera, *, force_range: tuple[float, float] | None = None,
                      legend: bool = True, slab_half_width: float | None = None, strong_only: bool = False,
                      particles: bool | None = None) -> np.ndarray:
        """The contact force network.

        Each ball-ball contact is a capsule between the two centres whose colour
        follows the "force" map over `force_range` [N] and whose pixel
        half-width is 1.2 px x force / (top of the range / `FORCE_RANGE_MEANS`)
        (for 720 rows, clipped to [0.6, 7] px; scaled with the image height but
        never below 0.5 px): both are fixed by the range, so give one range for
        every frame of a run and a colour and a width mean the same force
        throughout. Default range: 0 to the frame's largest force (one frame
        only). `strong_only` keeps the contacts above the frame's mean force
        (the strong chains). The caps are translucent plates, rings grey
        outlines. `slab_half_width` [m] keeps only contacts whose midpoint
        lies within |y| <= it (the paper's Fig. 11 slice, y = -2 to 2 mm), and
        by default (`particles`) draws the particles whose centres lie in the
        slab in pale grey under the chains, and the slab's cap grips in the
        caps' colour. Returns (height, width, 3) uint8.
        """
        force = frame.contact_force
        lo, hi = force_range if force_range is not None else (0.0, float(np.max(force, initial=0.0)))
        segments = frame.contact_segments
        mean_all = float(np.mean(force)) if force.size and np.mean(force) > 0 else 1.0
        keep = force > mean_all if strong_only else np.ones(force.shape, bool)
        if slab_half_width is not None:
            keep &= np.abs(segments[:, :, 1].mean(axis=1)) <= slab_half_width
        segments, force = segments[keep], force[keep]
        reference = hi / FORCE_RANGE_MEANS if hi > 0 else 1.0
        # Never below half a pixel, so that weak contacts stay visible in small images.
        half_width = np.maximum(np.clip(1.2 * force / reference, 0.6, 7.0) * self.line_scale, 0.5)
        outline, outline_width, outline_colour = self._ring_segments(frame, lambda p: np.ones(len(p), bool))
        centres = radii = colours = None
        if slab_half_width is not None and (particles is None or particles):
            inside = np.abs(frame.position[:, 1]) <= slab_half_width
            grips = np.abs(frame.grip_position[:, 1]) <= slab_half_width
            centres = np.concatenate([frame.position[inside], frame.grip_position[grips]])
            radii = np.concatenate([frame.radius[inside], frame.grip_radius[grips]])
            colours = np.concatenate([np.tile(np.asarray(SLICE_COLOR, np.uint8), (int(inside.sum()), 1)),
                                      _grip_colours(int(grips.sum()))])
            # Chains in front of their own balls: move them towards the eye by a specimen radius
            # (an orthographic side view is unchanged by a shift along its view axis).
            forward = camera.basis()[2]
            segments = segments - (frame.specimen_radius + slab_half_width) * forward
        image = self.render(camera, sphere_center=centres, sphere_radius=radii, sphere_color=colours,
                            segments=np.concatenate([segments, outline]),
                            segment_half_width_px=np.concatenate([half_width, outline_width]),
                            segment_color=np.concatenate([colormap(force, lo, hi, name="force"), outline_colour]),
                            # Fainter caps over the 3-D network, so chains seen through the top one keep their colour.
                            caps=cap_solids(frame, alpha=CAP_ALPHA if slab_half_width is not None else 0.25))
        if legend:
            what = "strong chains (above the mean force)" if strong_only else "all contacts"
            if slab_half_width is not None:
                what = f"slice |y| <= {slab_half_width * 1e3:g} mm, " + what
            image = annotate(image, title=frame_title(frame), subtitle=f"{what}: {len(force)} contacts",
                             bar=(lo, hi, "normal force [N]", "force"), **_guides(frame, camera))
        return image


FORCE_RANGE_MEANS = 5.0
"""The top of a force range stands for this many mean contact forces: a force of hi / 5 is drawn
1.2 px wide (the width a mean contact had when widths followed each frame's mean)."""


def _grip_colours(count: int) -> np.ndarray:
    return np.tile(np.asarray(GRIP_COLOR, np.uint8), (count, 1))


def cap_solids(frame: Frame, *, cut: tuple[float, float, float, float] | None = None,
               alpha: float = CAP_ALPHA) -> list[CapSolid]:
    """The frame's two cap plates (`tdem.viz.frame.cap_plates`) as translucent `CapSolid`s, optionally cut
    (none for a periodic cell)."""
    if frame.periodic:
        return []
    return [CapSolid(center=tuple(float(v) for v in plate.center), radius=plate.radius, thickness=plate.thickness,
                     color=CAP_PLATE_COLOR, alpha=alpha, cut=cut) for plate in cap_plates(frame)]


def _nice_length(target: float) -> float:
    """The 1, 2 or 5 x 10^k nearest below `target` (> 0)."""
    power = 10.0 ** math.floor(math.log10(target))
    for step in (5.0, 2.0, 1.0):
        if step * power <= target:
            return step * power
    return power


def _guides(frame: Frame, camera: Camera) -> dict:
    """Scale bar and shear arrow for `annotate`, in pixels of `camera`'s image.

    The scale bar (1, 2 or 5 x 10^k mm, about a quarter of the specimen
    diameter) is measured at the specimen axis (exact for an orthographic
    camera); the arrow points along +x (the shear direction) as it appears at the bottom cap, centred in
    the band under the specimen (`tdem.viz.frames.frame_cameras` leaves 12 % of the height free there).
    """
    radius, height = frame.specimen_radius, max(frame.specimen_height, 1e-9)
    bottom = np.asarray(frame.cap_bottom_position, float)
    centre = np.array([0.0, 0.0, bottom[2] + 0.5 * height])
    length = _nice_length(0.5 * radius)
    right = camera.basis()[0]
    a, b = camera.project(np.stack([centre, centre + length * right]))
    scale_px = float(np.linalg.norm(b - a))
    # The arrow: the image direction of +x at the bottom cap, drawn in the free band under the specimen.
    ends = camera.project(np.stack([bottom, bottom + [radius, 0.0, 0.0]]))
    direction = ends[1] - ends[0]
    direction = direction / (np.linalg.norm(direction) or 1.0)
    middle = np.array([0.5 * camera.width, 0.935 * camera.height])
    half = 0.1 * camera.width * direction
    half = half * min(1.0, 0.025 * camera.height / max(abs(half[1]), 1e-9))  # stay inside the band
    start, end = middle - half, middle + half
    return {"scale": (scale_px, f"{length * 1e3:g} mm"), "arrow": (tuple(start), tuple(end), "shear (+x)")}


def _data_range(values: np.ndarray) -> tuple[float, float]:
    if values.size == 0:
        return 0.0, 1.0
    return float(np.min(values)), float(np.max(values))


def frame_title(frame: Frame) -> str:
    """Stage, then (from the frame's /series values) shear strain, tau/sigma_v and sigma_v, step and time
    (and "the run failed here" on a failed run's last snapshot)."""
    v = frame.scalars
    parts = [frame.stage]
    if "shear_strain" in v and frame.stage == "shear":
        parts.append(f"gamma = {100 * v['shear_strain']:.2f} %")
    if "stress_ratio" in v and math.isfinite(v["stress_ratio"]) and frame.stage == "shear":
        parts.append(f"tau/sigma_v = {v['stress_ratio']:.3f}")
    if "vertical_stress" in v:
        parts.append(f"sigma_v = {v['vertical_stress'] / 1e3:.1f} kPa")
    parts.append(f"step {frame.step}   t = {frame.time:.4g} s")
    if frame.failed:
        parts.append("the run failed here")
    return "   ".join(parts)


def nice_ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    """About `count` round tick values (1, 2, 2.5 or 5 x 10^k apart) inside [lo, hi]."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / max(count - 1, 1)
    power = 10.0 ** math.floor(math.log10(raw))
    step = next(m * power for m in (1.0, 2.0, 2.5, 5.0, 10.0) if m * power >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    ticks = []
    value = first
    while value <= hi + 1e-9 * step:
        ticks.append(round(value / step) * step)
        value += step
    return ticks


def _tick_text(value: float, ticks: list[float]) -> str:
    step = abs(ticks[1] - ticks[0]) if len(ticks) > 1 else abs(value) or 1.0
    decimals = max(0, -math.floor(math.log10(step) + 1e-9)) if step > 0 else 0
    scaled = step * 10 ** decimals
    if abs(scaled - round(scaled)) > 1e-6 and decimals < 6:  # 2.5 x 10^k
        decimals += 1
    return f"{value:.{decimals}f}"


# ----------------------------------------------------------------------------- legend, PNG

def annotate(image: np.ndarray, *, title: str | None = None, subtitle: str | None = None,
             bar: tuple[float, float, str, str] | None = None, scale: tuple[float, str] | None = None,
             arrow: tuple[tuple[float, float], tuple[float, float], str] | None = None) -> np.ndarray:
    """Title and subtitle (top left), a colour bar (right), a scale bar (bottom left), an arrow.

    `bar` is (vmin, vmax, label, colormap name) in the bar's unit, labelled with
    a few round ticks (`nice_ticks`) and `label` above; `scale` is (length
    [px], text); `arrow` is (start, end, text) in pixel coordinates (column,
    row). Returns a new (H, W, 3) uint8 image.
    """
    from PIL import Image, ImageDraw, ImageFont

    height, width = image.shape[:2]
    font_px = max(9, round(height / 42))
    font = ImageFont.load_default(size=font_px)
    small = ImageFont.load_default(size=max(8, round(0.85 * font_px)))
    canvas = Image.fromarray(np.ascontiguousarray(image))
    draw = ImageDraw.Draw(canvas)
    ink = (30, 30, 30)
    edge = round(0.015 * width)
    if title:
        draw.text((edge, round(0.015 * height)), title, fill=ink, font=font)
    if subtitle:
        draw.text((edge, round(0.015 * height) + round(1.3 * font_px)), subtitle, fill=(90, 90, 90), font=small)
    if bar is not None:
        vmin, vmax, label, name = bar
        gap = max(3, font_px // 3)
        ticks = nice_ticks(vmin, vmax)
        texts = [_tick_text(t, ticks) for t in ticks]
        bar_w = max(6, round(width / 80))
        bar_h = round(0.45 * height)
        # Right-aligned so the longest tick label ends `edge` pixels from the border.
        x0 = width - edge - round(max(font.getlength(t) for t in texts)) - gap - bar_w
        y0 = (height - bar_h) // 2
        ramp = (COLORMAPS[name][np.linspace(255, 0, bar_h).round().astype(int)] * 255).round().astype(np.uint8)
        canvas.paste(Image.fromarray(np.repeat(ramp[:, None, :], bar_w, axis=1)), (x0, y0))
        draw.rectangle((x0 - 1, y0 - 1, x0 + bar_w, y0 + bar_h), outline=ink)
        for value, text in zip(ticks, texts):
            y = y0 + bar_h - (value - vmin) / (vmax - vmin) * bar_h if vmax > vmin else y0 + bar_h / 2
            draw.line((x0 + bar_w, y, x0 + bar_w + gap - 1, y), fill=ink)
            draw.text((x0 + bar_w + gap, y), text, fill=ink, font=font, anchor="lm")
        # The label is centred over the bar unless that would run off the right border.
        label_right = min(x0 + bar_w / 2 + font.getlength(label) / 2, width - edge)
        draw.text((label_right, y0 - font_px), label, fill=ink, font=font, anchor="rs")
    if scale is not None:
        length, text = scale
        x0, y = edge, height - edge - font_px
        tick = max(3, font_px // 3)
        line_w = max(2, round(height / 360))
        draw.line((x0, y, x0 + length, y), fill=ink, width=line_w)
        for x in (x0, x0 + length):
            draw.line((x, y - tick, x, y + tick), fill=ink, width=line_w)
        draw.text((x0 + length / 2, y - tick - 2), text, fill=ink, font=font, anchor="ms")
    if arrow is not None:
        (x0, y0), (x1, y1), text = arrow
        colour = (200, 40, 30)
        line_w = max(2, round(height / 240))
        draw.line((x0, y0, x1, y1), fill=colour, width=line_w)
        dx, dy = x1 - x0, y1 - y0
        norm = math.hypot(dx, dy) or 1.0
        ux, uy = dx / norm, dy / norm
        head = max(6.0, 1.2 * font_px)
        draw.polygon([(x1 + 0.4 * head * ux, y1 + 0.4 * head * uy),
                      (x1 - head * ux - 0.5 * head * uy, y1 - head * uy + 0.5 * head * ux),
                      (x1 - head * ux + 0.5 * head * uy, y1 - head * uy - 0.5 * head * ux)], fill=colour)
        draw.text((x1 + 0.9 * head * ux + 0.6 * head, y1 + 0.9 * head * uy), text, fill=colour, font=font,
                  anchor="lm")
    return np.asarray(canvas)


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Write a (H, W, 3) uint8 image as PNG; zlib level 1 is ~2-3x faster than Pillow's default."""
    import imageio.v3 as iio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, np.ascontiguousarray(image, dtype=np.uint8), extension=".png", compress_level=1)
    return path
