"""Top-down pictures of a recorded flight: an animated GIF and a trajectory plot of one training area.

The GIF is drawn with PIL straight into a fixed palette, so hundreds of frames take a few seconds; the
plot is a matplotlib figure rendered off-screen. Both read the shapes through the same helpers
(`box_corners_xy`, `shape_extent_xy`, `ROLE_FILL_RGB`), so a box has the same corners and colours in both.
`PixelTransform` is the one mapping from world metres to GIF pixels; tests use it to find a drone on screen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Polygon, Rectangle
from PIL import Image, ImageDraw, ImageFont

from sim_bullet.geometry import AreaLayout, Box, Cylinder, FlightRecord, Shape

RGB = tuple[int, int, int]

MIN_DRONE_RADIUS_PX = 3.0
MAX_GIF_FPS = 50  # GIF delays are whole centiseconds and viewers slow down delays under 20 ms

BACKGROUND_RGB: RGB = (250, 250, 251)
FLOOR_RGB: RGB = (233, 236, 240)
GRID_RGB: RGB = (221, 225, 231)
TEXT_RGB: RGB = (33, 37, 41)
CRASH_RGB: RGB = (110, 110, 110)
LEADER_RING_RGB: RGB = (20, 20, 20)

ROLE_FILL_RGB: dict[str, RGB] = {
    "boundary": (52, 60, 72),
    "alley": (128, 142, 160),
    "obstacle": (176, 84, 62),
}
ROLE_EDGE_RGB: dict[str, RGB] = {
    "boundary": (30, 35, 43),
    "alley": (88, 100, 116),
    "obstacle": (120, 52, 36),
}
ROLE_DRAW_ORDER = ("boundary", "alley", "obstacle")

# tab10 without its red, brown and grey (too close to obstacles and crashes), plus a dark indigo.
DRONE_RGB: tuple[RGB, ...] = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (148, 103, 189),
    (23, 190, 207),
    (227, 119, 194),
    (188, 189, 34),
    (57, 59, 121),
)

COLLISION_RGB: dict[str, RGB] = {
    "drone": (255, 170, 0),
    "obstacle": (230, 40, 40),
    "boundary": (170, 0, 170),
    "ground": (60, 60, 60),
}
OTHER_COLLISION_RGB: RGB = (255, 170, 0)

# Zone rings: base colour and how far it is blended towards the floor (1 = invisible), drawn largest first.
ZONE_STYLE: dict[str, tuple[RGB, float]] = {
    "sense": ((70, 100, 150), 0.86),
    "good_outer": ((44, 160, 44), 0.62),
    "good_inner": ((44, 160, 44), 0.62),
    "too_close": ((214, 39, 40), 0.55),
}
OTHER_ZONE_STYLE: tuple[RGB, float] = ((90, 90, 90), 0.75)
TRAIL_FLOOR_MIX = (0.78, 0.55, 0.3)  # oldest third of a trail to newest
FLASH_S = 0.5  # how long a collision flash stays on screen (at least one frame)


def mix_rgb(colour: RGB, towards: RGB, fraction: float) -> RGB:
    """`colour` moved `fraction` of the way to `towards`, rounded to whole channel values."""
    return tuple(round(c + (t - c) * fraction) for c, t in zip(colour, towards, strict=True))


def drone_rgb(local_index: int) -> RGB:
    """Colour of the drone at `local_index` among the drones of its area."""
    return DRONE_RGB[local_index % len(DRONE_RGB)]


def box_corners_xy(box: Box) -> np.ndarray:
    """(4, 2) world xy of the box's footprint corners, counter-clockwise, yaw applied about its centre."""
    hx, hy = box.half_extents_m[0], box.half_extents_m[1]
    local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    c, s = math.cos(box.yaw_rad), math.sin(box.yaw_rad)
    return local @ np.array([[c, s], [-s, c]]) + np.asarray(box.center_m[:2], dtype=float)


def shape_extent_xy(shape: Shape) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) of the shape's footprint."""
    if isinstance(shape, Box):
        corners = box_corners_xy(shape)
        return corners[:, 0].min(), corners[:, 0].max(), corners[:, 1].min(), corners[:, 1].max()
    x, y = shape.center_m[0], shape.center_m[1]
    r = shape.radius_m
    return x - r, x + r, y - r, y + r


def _view_extent_m(layout: AreaLayout) -> tuple[float, float, float, float]:
    """Floor bounds grown to hold every shape's footprint."""
    x0, x1, y0, y1 = layout.bounds_m
    for shape in layout.shapes:
        sx0, sx1, sy0, sy1 = shape_extent_xy(shape)
        x0, x1, y0, y1 = min(x0, sx0), max(x1, sx1), min(y0, sy0), max(y1, sy1)
    return x0, x1, y0, y1


@dataclass(frozen=True)
class PixelTransform:
    """World xy metres to image pixels of one area: x to the right, y up on screen, one scale for both.

    Pixel (i, j) covers [i, i + 1) x [j, j + 1) of `to_px` output, so `np.floor` gives the pixel index.
    """

    x_min_m: float
    y_max_m: float
    px_per_m: float
    width_px: int
    height_px: int
    header_px: int

    def to_px(self, xy_m: np.ndarray) -> np.ndarray:
        """(..., 2) float pixel coordinates of world points (..., >= 2); columns past x, y are ignored."""
        xy = np.asarray(xy_m, dtype=float)
        px = np.empty((*xy.shape[:-1], 2))
        px[..., 0] = (xy[..., 0] - self.x_min_m) * self.px_per_m
        px[..., 1] = (self.y_max_m - xy[..., 1]) * self.px_per_m
        return px

    def to_pixel_index(self, xy_m: np.ndarray) -> np.ndarray:
        """(..., 2) integer (column, row) of the pixel holding each world point."""
        return np.floor(self.to_px(xy_m)).astype(int)


def _header_font_px(width_px: int) -> int:
    return int(np.clip(round(width_px / 42), 10, 22))


def area_pixel_transform(layout: AreaLayout, width_px: int) -> PixelTransform:
    """The GIF's mapping for `layout` at `width_px`: image aspect = floor aspect, floor centred.

    The margin around the floor is the same fraction of the floor on every side (so the aspect ratio holds)
    and is wide enough for the walls that stand outside the floor plus the header text line on top.
    """
    if width_px < 64:
        raise ValueError(f"width_px must be at least 64, got {width_px}")
    x0, x1, y0, y1 = layout.bounds_m
    size_x, size_y = x1 - x0, y1 - y0
    if size_x <= 0 or size_y <= 0:
        raise ValueError(f"area {layout.index} has a non-positive floor size {layout.size_m}")
    height_px = max(round(width_px * size_y / size_x), 1)
    header_px = _header_font_px(width_px) + 8
    ex0, ex1, ey0, ey1 = _view_extent_m(layout)
    wall_fraction = max((x0 - ex0) / size_x, (ex1 - x1) / size_x, (y0 - ey0) / size_y, (ey1 - y1) / size_y)
    # Top margin in pixels is fraction * height_px / (1 + 2 fraction); solve for the header's share.
    header_fraction = header_px / max(height_px - 2 * header_px, 1)
    fraction = min(0.02 + wall_fraction + header_fraction, 0.5)
    px_per_m = width_px / (size_x * (1 + 2 * fraction))
    centre_x, centre_y = (x0 + x1) / 2, (y0 + y1) / 2
    return PixelTransform(
        x_min_m=centre_x - width_px / (2 * px_per_m),
        y_max_m=centre_y + height_px / (2 * px_per_m),
        px_per_m=px_per_m,
        width_px=width_px,
        height_px=height_px,
        header_px=header_px,
    )


def _select_area(record: FlightRecord, area: int) -> tuple[AreaLayout, np.ndarray]:
    """The layout of `area` and the indices of its drones; ValueError when there is nothing to draw."""
    steps = np.asarray(record.t_s).shape[0]
    if steps == 0:
        raise ValueError("the flight record is empty (T == 0): there is nothing to render")
    layouts = {layout.index: layout for layout in record.areas}
    if area not in layouts:
        raise ValueError(f"area {area} does not exist; the record holds areas {sorted(layouts)}")
    drones = np.flatnonzero(np.asarray(record.area_of_drone) == area)
    if drones.size == 0:
        raise ValueError(f"the record holds no drone in area {area}")
    pos_shape = np.shape(record.pos_m)
    if len(pos_shape) != 3 or pos_shape[0] != steps or pos_shape[2] != 3:
        raise ValueError(f"pos_m must have shape (T={steps}, D, 3), got {pos_shape}")
    if np.shape(record.alive) != pos_shape[:2]:
        raise ValueError(f"alive must have shape {pos_shape[:2]}, got {np.shape(record.alive)}")
    return layouts[area], drones


def _last_alive_step(alive: np.ndarray) -> np.ndarray:
    """(T, D) index of the latest step <= t at which each drone was alive, -1 before its first."""
    steps = np.arange(alive.shape[0])[:, None]
    return np.maximum.accumulate(np.where(alive, steps, -1), axis=0)


def _area_collisions(record: FlightRecord, drones: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Collisions of the area's drones as (t_s, local drone index, kind), in time order."""
    local_of = {int(d): i for i, d in enumerate(drones)}
    hits = sorted((t, local_of[int(d)], kind) for t, d, kind in record.collisions if int(d) in local_of)
    return (
        np.array([h[0] for h in hits], dtype=float),
        np.array([h[1] for h in hits], dtype=int),
        [h[2] for h in hits],
    )


def frame_sample_indices(t_s: np.ndarray, fps: float, max_frames: int) -> tuple[np.ndarray, float]:
    """Record indices shown by each GIF frame, and the playback speed-up over real time.

    Frames are 1 / fps apart in flight time (real-time playback) when that gives at most `max_frames`;
    otherwise `max_frames` frames spread evenly over the flight, played faster. Each frame shows the latest
    sample at or before its time.
    """
    t = np.asarray(t_s, dtype=float)
    duration = float(t[-1] - t[0])
    real_time_frames = math.floor(duration * fps + 1e-9) + 1
    if real_time_frames <= max_frames:
        times, speedup = t[0] + np.arange(real_time_frames) / fps, 1.0
    else:
        times = np.linspace(t[0], t[-1], max_frames)
        speedup = duration * fps / (max_frames - 1) if max_frames > 1 else 1.0
    indices = np.searchsorted(t, times + 1e-9 * max(1.0, abs(t[-1])), side="right") - 1
    return np.clip(indices, 0, t.size - 1), speedup


def _frame_durations_ms(frames: int, fps: float) -> list[int]:
    """Per-frame delays in whole centiseconds whose running sum tracks frames / fps exactly."""
    edges_cs = np.round(np.arange(frames + 1) * 100.0 / fps).astype(int)
    return [int(v) * 10 for v in np.maximum(np.diff(edges_cs), 2)]


def _grid_step_m(size_m: float) -> float:
    """A round grid spacing giving four to twelve lines across the longer floor side."""
    for step in (0.1, 0.2, 0.25, 0.5, 1.0, 2.0, 2.5, 5.0, 10.0, 20.0, 50.0):
        if size_m / step <= 12:
            return step
    return 10.0 ** math.ceil(math.log10(size_m / 10))


@lru_cache(maxsize=8)
def _font(size_px: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    return ImageFont.load_default(size=size_px)


class _Palette:
    """A fixed GIF palette: every colour drawn, plus a text-to-background ramp for anti-aliased text."""

    def __init__(self, colours: list[RGB]) -> None:
        ramp = [mix_rgb(TEXT_RGB, BACKGROUND_RGB, f) for f in np.linspace(0, 1, 24)]
        entries = list(dict.fromkeys([*colours, *ramp]))
        if len(entries) > 256:
            raise ValueError(f"the GIF needs {len(entries)} colours, more than a palette's 256")
        self.index = {rgb: i for i, rgb in enumerate(entries)}
        flat = [v for rgb in entries for v in rgb]
        flat += list(BACKGROUND_RGB) * (256 - len(entries))
        self.image = Image.new("P", (1, 1))
        self.image.putpalette(flat)

    def __getitem__(self, rgb: RGB) -> int:
        return self.index[rgb]

    def new_image(self, size: tuple[int, int], rgb: RGB) -> Image.Image:
        image = Image.new("P", size, self[rgb])
        image.putpalette(self.image.getpalette())
        return image


def _zone_rings(zones_m: dict[str, float]) -> list[tuple[float, RGB]]:
    """(radius, colour) of each zone present, largest first."""
    rings = []
    for name, radius in zones_m.items():
        base, fraction = ZONE_STYLE.get(name, OTHER_ZONE_STYLE)
        if radius > 0:
            rings.append((float(radius), mix_rgb(base, FLOOR_RGB, fraction)))
    return sorted(rings, key=lambda ring: -ring[0])


def _draw_shapes(draw: ImageDraw.ImageDraw, layout: AreaLayout, transform: PixelTransform, pal: _Palette) -> None:
    for role in ROLE_DRAW_ORDER:
        fill, edge = pal[ROLE_FILL_RGB[role]], pal[ROLE_EDGE_RGB[role]]
        for shape in layout.shapes:
            if shape.role != role:
                continue
            if isinstance(shape, Cylinder):
                cx, cy = transform.to_px(np.asarray(shape.center_m[:2]))
                r = max(shape.radius_m * transform.px_per_m, 1.0)
                draw.ellipse((cx - r, cy - r, cx + r, cy + r), fill=fill, outline=edge)
            else:
                corners = transform.to_px(box_corners_xy(shape))
                draw.polygon([tuple(p) for p in corners], fill=fill, outline=edge)


def _floor_image(layout: AreaLayout, transform: PixelTransform, pal: _Palette) -> Image.Image:
    """Background, floor and grid: the part of every frame that never changes."""
    image = pal.new_image((transform.width_px, transform.height_px), BACKGROUND_RGB)
    draw = ImageDraw.Draw(image)
    x0, x1, y0, y1 = layout.bounds_m
    (fx0, fy0), (fx1, fy1) = transform.to_px(np.array([[x0, y1], [x1, y0]]))
    draw.rectangle((fx0, fy0, fx1, fy1), fill=pal[FLOOR_RGB])
    step = _grid_step_m(max(x1 - x0, y1 - y0))
    for gx in np.arange(math.ceil(x0 / step) * step, x1, step):
        px = transform.to_px(np.array([gx, 0.0]))[0]
        draw.line((px, fy0, px, fy1), fill=pal[GRID_RGB])
    for gy in np.arange(math.ceil(y0 / step) * step, y1, step):
        py = transform.to_px(np.array([0.0, gy]))[1]
        draw.line((fx0, py, fx1, py), fill=pal[GRID_RGB])
    return image


def render_gif(
    record: FlightRecord,
    path: str | Path,
    *,
    area: int = 0,
    fps: int = 15,
    max_frames: int = 300,
    width_px: int = 640,
    trail_s: float = 3.0,
    drone_radius_m: float | None = None,
) -> Path:
    """Write a top-down GIF of one area of `record` to `path` and return the path.

    Each frame shows walls and obstacles, every alive drone at true size (at least a few pixels) with its
    zone rings and the trail of its last `trail_s` seconds, leaders ringed in black, crashed drones as a
    grey cross where they were last alive, a short flash where a collision happened, and a header with the
    flight time and the alive count. Frames follow flight time at `fps` (see `frame_sample_indices`).
    """
    layout, drones = _select_area(record, area)
    if not 0 < fps <= MAX_GIF_FPS:
        raise ValueError(f"fps must be in (0, {MAX_GIF_FPS}], got {fps}")
    if max_frames < 1:
        raise ValueError(f"max_frames must be at least 1, got {max_frames}")
    if trail_s < 0:
        raise ValueError(f"trail_s must be non-negative, got {trail_s}")
    transform = area_pixel_transform(layout, width_px)
    t_s = np.asarray(record.t_s, dtype=float)
    sample_of_frame, speedup = frame_sample_indices(t_s, fps, max_frames)
    frame_times = t_s[0] + np.arange(sample_of_frame.size) * speedup / fps

    n_drones = drones.size
    xy_px = transform.to_px(np.asarray(record.pos_m)[:, drones, :2])
    alive = np.asarray(record.alive, dtype=bool)[:, drones]
    last_alive = _last_alive_step(alive)
    leader = np.zeros(n_drones, bool) if record.leader is None else np.asarray(record.leader, bool)[drones]
    hit_t, hit_drone, hit_kind = _area_collisions(record, drones)
    hit_step = np.clip(np.searchsorted(t_s, hit_t, side="right") - 1, 0, t_s.size - 1)
    flash_s = max(FLASH_S, 1.5 * speedup / fps)

    rings = _zone_rings(record.zones_m)
    colours = [drone_rgb(i) for i in range(min(n_drones, len(DRONE_RGB)))]
    edges = {c: mix_rgb(c, TEXT_RGB, 0.35) for c in colours}
    trails = {c: [mix_rgb(c, FLOOR_RGB, f) for f in TRAIL_FLOOR_MIX] for c in colours}
    pal = _Palette(
        [BACKGROUND_RGB, FLOOR_RGB, GRID_RGB, TEXT_RGB, CRASH_RGB, LEADER_RING_RGB]
        + list(ROLE_FILL_RGB.values())
        + list(ROLE_EDGE_RGB.values())
        + [*COLLISION_RGB.values(), OTHER_COLLISION_RGB]
        + [rgb for _, rgb in rings]
        + colours
        + list(edges.values())
        + [rgb for levels in trails.values() for rgb in levels]
    )
    floor = _floor_image(layout, transform, pal)

    scale = transform.px_per_m
    dot_r = max((drone_radius_m or record.drone_radius_m) * scale, MIN_DRONE_RADIUS_PX)
    ring_px = [(r * scale, pal[rgb]) for r, rgb in rings]
    font_px = _header_font_px(width_px)
    font = _font(font_px)
    grid_step = _grid_step_m(max(layout.size_m))
    header_right = f"area {area}   grid {grid_step:g} m" + (f"   {speedup:.1f}x speed" if speedup > 1.01 else "")

    frames = []
    for frame_time, step in zip(frame_times, sample_of_frame, strict=True):
        image = floor.copy()
        draw = ImageDraw.Draw(image)
        alive_now = alive[step]
        centres = xy_px[step]
        for d in np.flatnonzero(alive_now):
            cx, cy = centres[d]
            for r, ink in ring_px:
                draw.ellipse((cx - r, cy - r, cx + r, cy + r), outline=ink)
        _draw_shapes(draw, layout, transform, pal)

        trail_start = np.searchsorted(t_s, t_s[step] - trail_s, side="left")
        for d in range(n_drones):
            end = last_alive[step, d]
            points = xy_px[trail_start : end + 1, d]
            if points.shape[0] < 2:
                continue
            cuts = np.linspace(0, points.shape[0] - 1, len(TRAIL_FLOOR_MIX) + 1).round().astype(int)
            for level, rgb in enumerate(trails[drone_rgb(d)]):
                segment = points[cuts[level] : cuts[level + 1] + 1]
                if segment.shape[0] >= 2:
                    draw.line(segment.ravel().tolist(), fill=pal[rgb], width=2)

        cross = max(dot_r, 4.0)
        for d in np.flatnonzero(~alive_now):
            cx, cy = xy_px[max(last_alive[step, d], 0), d]
            draw.line((cx - cross, cy - cross, cx + cross, cy + cross), fill=pal[CRASH_RGB], width=2)
            draw.line((cx - cross, cy + cross, cx + cross, cy - cross), fill=pal[CRASH_RGB], width=2)

        for d in np.flatnonzero(alive_now):
            cx, cy = centres[d]
            colour = drone_rgb(d)
            if leader[d]:
                lr = dot_r + 3
                draw.ellipse((cx - lr, cy - lr, cx + lr, cy + lr), outline=pal[LEADER_RING_RGB], width=2)
            draw.ellipse((cx - dot_r, cy - dot_r, cx + dot_r, cy + dot_r), fill=pal[colour], outline=pal[edges[colour]])

        age = frame_time - hit_t
        for k in np.flatnonzero((age >= 0) & (age < flash_s)):
            cx, cy = xy_px[hit_step[k], hit_drone[k]]
            ink = pal[COLLISION_RGB.get(hit_kind[k], OTHER_COLLISION_RGB)]
            inner = dot_r + 4 + 6 * age[k] / flash_s
            outer = inner + 6
            draw.ellipse((cx - inner, cy - inner, cx + inner, cy + inner), outline=ink, width=2)
            for angle in np.arange(8) * np.pi / 4 + np.pi / 8:
                ux, uy = math.cos(angle), math.sin(angle)
                draw.line((cx + inner * ux, cy + inner * uy, cx + outer * ux, cy + outer * uy), fill=ink, width=2)

        header = Image.new("RGB", (transform.width_px, transform.header_px), BACKGROUND_RGB)
        header_draw = ImageDraw.Draw(header)
        header_left = f"t = {frame_time:6.2f} s    alive {int(alive_now.sum())}/{n_drones}"
        header_draw.text((6, 4), header_left, fill=TEXT_RGB, font=font)
        right_x = transform.width_px - 6 - header_draw.textlength(header_right, font=font)
        header_draw.text((right_x, 4), header_right, fill=TEXT_RGB, font=font)
        image.paste(header.quantize(palette=pal.image, dither=Image.Dither.NONE), (0, 0))
        frames.append(image)

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(
        path,
        save_all=True,
        append_images=frames[1:],
        duration=_frame_durations_ms(len(frames), fps),
        loop=0,
        optimize=True,
    )
    return path


def _rgb01(rgb: RGB) -> tuple[float, float, float]:
    return rgb[0] / 255, rgb[1] / 255, rgb[2] / 255


def render_trajectories_png(record: FlightRecord, path: str | Path, *, area: int = 0, dpi: int = 150) -> Path:
    """Write a plot of one area of `record` to `path` (PNG) and return the path.

    Top: the area's shapes and each drone's xy track (circle at start, square at the end, a cross where it
    crashed), collisions starred by kind. Bottom: altitude over time per drone.
    """
    layout, drones = _select_area(record, area)
    t_s = np.asarray(record.t_s, dtype=float)
    pos = np.asarray(record.pos_m, dtype=float)[:, drones]
    alive = np.asarray(record.alive, dtype=bool)[:, drones]
    leader = np.zeros(drones.size, bool) if record.leader is None else np.asarray(record.leader, bool)[drones]
    hit_t, hit_drone, hit_kind = _area_collisions(record, drones)
    hit_step = np.clip(np.searchsorted(t_s, hit_t, side="right") - 1, 0, t_s.size - 1)

    ex0, ex1, ey0, ey1 = _view_extent_m(layout)
    pad = 0.03 * max(ex1 - ex0, ey1 - ey0)
    map_w_in = 5.6
    map_h_in = float(np.clip(map_w_in * (ey1 - ey0) / (ex1 - ex0), 2.2, 7.5))
    legend_w_in = 1.9
    fig = Figure(figsize=(map_w_in + legend_w_in + 0.8, map_h_in + 2.4), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, 2, height_ratios=[map_h_in, 1.6], width_ratios=[map_w_in, legend_w_in])
    ax_map, ax_legend, ax_z = (
        fig.add_subplot(grid[0, 0]),
        fig.add_subplot(grid[0, 1]),
        fig.add_subplot(grid[1, :]),
    )
    ax_legend.axis("off")

    x0, x1, y0, y1 = layout.bounds_m
    ax_map.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, facecolor=_rgb01(FLOOR_RGB), edgecolor="none"))
    for role in ROLE_DRAW_ORDER:
        style = {
            "facecolor": _rgb01(ROLE_FILL_RGB[role]),
            "edgecolor": _rgb01(ROLE_EDGE_RGB[role]),
            "lw": 0.6,
        }
        for shape in (s for s in layout.shapes if s.role == role):
            if isinstance(shape, Cylinder):
                ax_map.add_patch(Circle(shape.center_m[:2], shape.radius_m, **style))
            else:
                ax_map.add_patch(Polygon(box_corners_xy(shape), closed=True, **style))

    crashed = ~alive[-1]
    for d, drone in enumerate(drones):
        colour = _rgb01(drone_rgb(d))
        steps = np.flatnonzero(alive[:, d])
        if steps.size == 0:
            continue
        track = np.where(alive[:, d, None], pos[:, d], np.nan)
        label = f"drone {drone}" + (" (leader)" if leader[d] else "")
        width = 2.2 if leader[d] else 1.3
        ax_map.plot(track[:, 0], track[:, 1], color=colour, lw=width, label=label, zorder=3)
        ax_map.plot(*pos[steps[0], d, :2], "o", color=colour, ms=6, mec="white", mew=0.8, zorder=4)
        end_marker = {"marker": "x", "ms": 8, "mew": 2.2} if crashed[d] else {"marker": "s", "ms": 6}
        ax_map.plot(*pos[steps[-1], d, :2], color=colour, ls="none", zorder=6, **end_marker)
        ax_z.plot(t_s, track[:, 2], color=colour, lw=width)
        if crashed[d]:
            ax_z.plot(t_s[steps[-1]], pos[steps[-1], d, 2], "x", color=colour, ms=7, mew=2)

    kinds_seen = list(dict.fromkeys(hit_kind))
    for kind in kinds_seen:
        chosen = np.array([k == kind for k in hit_kind])
        points = pos[hit_step[chosen], hit_drone[chosen]]
        ax_map.scatter(
            points[:, 0],
            points[:, 1],
            marker="*",
            s=140,
            zorder=5,
            linewidths=0.6,
            edgecolors="black",
            color=_rgb01(COLLISION_RGB.get(kind, OTHER_COLLISION_RGB)),
        )

    marker_keys = [
        Line2D([], [], color="0.35", marker="o", ls="none", ms=6, label="start"),
        Line2D([], [], color="0.35", marker="s", ls="none", ms=6, label="end"),
        Line2D([], [], color="0.35", marker="x", ls="none", ms=8, mew=2.2, label="crash"),
    ] + [
        Line2D(
            [],
            [],
            color=_rgb01(COLLISION_RGB.get(k, OTHER_COLLISION_RGB)),
            marker="*",
            ls="none",
            ms=11,
            mec="black",
            mew=0.6,
            label=f"collision: {k}",
        )
        for k in kinds_seen
    ]
    handles, _ = ax_map.get_legend_handles_labels()
    ax_legend.legend(handles=handles + marker_keys, loc="upper left", fontsize=8, frameon=False, borderaxespad=0)

    ax_map.set_xlim(ex0 - pad, ex1 + pad)
    ax_map.set_ylim(ey0 - pad, ey1 + pad)
    ax_map.set_aspect("equal", adjustable="box")
    ax_map.set_xlabel("x east [m]")
    ax_map.set_ylabel("y north [m]")
    duration = t_s[-1] - t_s[0]
    title = f"Area {area}: {duration:.1f} s, {drones.size} drones"
    if crashed.any():
        title += f", {int(crashed.sum())} crashed"
    ax_map.set_title(title)

    ax_z.set_xlim(t_s[0], t_s[-1] if duration > 0 else t_s[0] + 1)
    ax_z.set_ylim(0, 1.15 * max(float(np.nanmax(pos[..., 2], initial=0.0)), 0.1))
    ax_z.set_xlabel("time [s]")
    ax_z.set_ylabel("altitude z [m]")
    ax_z.grid(alpha=0.3)

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path
