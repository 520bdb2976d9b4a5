"""Flight rendering: GIF pixels land where the world says, the PNG is written, bad input fails."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from PIL import Image

from sim_bullet.geometry import AreaLayout, Box, Cylinder, FlightRecord
from sim_bullet.render import (
    CRASH_RGB,
    FLOOR_RGB,
    ROLE_FILL_RGB,
    area_pixel_transform,
    box_corners_xy,
    drone_rgb,
    frame_sample_indices,
    render_gif,
    render_trajectories_png,
)

SIZE_M = (4.0, 3.0)
RATE_HZ = 50
DURATION_S = 10.0
CIRCLE_RADIUS_M = 1.0
CRASH_DRONE, CRASH_T_S = 1, 5.0
CYLINDER_OFFSET_M = (1.3, -0.8)
BOX_OFFSET_M, BOX_HALF_M, BOX_YAW_RAD = (-1.4, 1.0), (0.4, 0.15), math.radians(30)


def _walls(origin: tuple[float, float], thickness: float = 0.1) -> tuple[Box, ...]:
    (ox, oy), (sx, sy), h = origin, SIZE_M, thickness / 2
    return (
        Box((ox, oy + sy / 2 + h, 0.5), (sx / 2 + thickness, h, 0.5), 0.0, "boundary"),
        Box((ox, oy - sy / 2 - h, 0.5), (sx / 2 + thickness, h, 0.5), 0.0, "boundary"),
        Box((ox + sx / 2 + h, oy, 0.5), (h, sy / 2, 0.5), 0.0, "boundary"),
        Box((ox - sx / 2 - h, oy, 0.5), (h, sy / 2, 0.5), 0.0, "boundary"),
    )


def _area(index: int, origin: tuple[float, float]) -> AreaLayout:
    ox, oy = origin
    shapes = (
        *_walls(origin),
        Cylinder((ox + CYLINDER_OFFSET_M[0], oy + CYLINDER_OFFSET_M[1], 0.5), 0.25, 1.0, "obstacle"),
        Box((ox + BOX_OFFSET_M[0], oy + BOX_OFFSET_M[1], 0.5), (*BOX_HALF_M, 0.5), BOX_YAW_RAD, "obstacle"),
    )
    return AreaLayout(index, origin, SIZE_M, 2.0, shapes, np.zeros((3, 3)))


def _circle_xy(origin: tuple[float, float], t_s: np.ndarray, phase: float) -> np.ndarray:
    angle = 2 * np.pi * t_s / DURATION_S + phase
    return np.stack([origin[0] + CIRCLE_RADIUS_M * np.cos(angle), origin[1] + CIRCLE_RADIUS_M * np.sin(angle)], -1)


@pytest.fixture(scope="module")
def record() -> FlightRecord:
    """Two 4 x 3 m areas, three drones each on one circle in 10 s, 120 degrees apart; drone 1 crashes."""
    areas = [_area(0, (0.0, 0.0)), _area(1, (6.0, 0.0))]
    t_s = np.arange(0.0, DURATION_S, 1 / RATE_HZ)
    pos = np.zeros((t_s.size, 6, 3))
    for drone in range(6):
        area = areas[drone // 3]
        pos[:, drone, :2] = _circle_xy(area.origin_m, t_s, 2 * np.pi * (drone % 3) / 3)
        pos[:, drone, 2] = 1.0
    alive = np.ones((t_s.size, 6), bool)
    crashed = t_s >= CRASH_T_S
    alive[crashed, CRASH_DRONE] = False
    pos[crashed, CRASH_DRONE] = pos[np.argmax(crashed) - 1, CRASH_DRONE] * [1, 1, 0]
    return FlightRecord(
        t_s=t_s,
        pos_m=pos,
        vel_m_s=np.gradient(pos, t_s, axis=0),
        alive=alive,
        area_of_drone=np.repeat([0, 1], 3),
        areas=areas,
        zones_m={"too_close": 0.15, "good_inner": 0.3, "good_outer": 0.6, "sense": 2.0},
        collisions=[(CRASH_T_S, CRASH_DRONE, "obstacle")],
        leader=np.array([True, False, False, True, False, False]),
    )


@pytest.fixture(scope="module")
def gif_frames(record: FlightRecord, tmp_path_factory: pytest.TempPathFactory) -> list[np.ndarray]:
    path = render_gif(record, tmp_path_factory.mktemp("gif") / "area0.gif", area=0, fps=15, width_px=320)
    with Image.open(path) as gif:
        frames = []
        for k in range(gif.n_frames):
            gif.seek(k)
            frames.append(np.asarray(gif.convert("RGB")))
    return frames


def _pixel(frame: np.ndarray, column_row: np.ndarray) -> tuple[int, ...]:
    column, row = column_row
    return tuple(int(v) for v in frame[row, column])


def test_gif_has_real_time_frames_and_area_aspect(record: FlightRecord, gif_frames: list[np.ndarray]) -> None:
    real_time_frames = math.floor(record.t_s[-1] * 15 + 1e-9) + 1
    assert len(gif_frames) == real_time_frames == 150
    height, width, _ = gif_frames[0].shape
    assert width == 320
    assert height == round(320 * SIZE_M[1] / SIZE_M[0])


def test_gif_frame_delays_play_in_real_time(record: FlightRecord, tmp_path) -> None:
    path = render_gif(record, tmp_path / "a.gif", area=1, fps=15, width_px=160)
    delays = []
    with Image.open(path) as gif:
        for k in range(gif.n_frames):
            gif.seek(k)
            delays.append(gif.info["duration"])
    assert abs(sum(delays) - 1000 * len(delays) / 15) <= 10


def test_gif_subsampling_honours_max_frames(record: FlightRecord, tmp_path) -> None:
    path = render_gif(record, tmp_path / "few.gif", area=1, fps=15, max_frames=40, width_px=200)
    with Image.open(path) as gif:
        assert gif.n_frames == 40
        assert gif.size == (200, 150)
    indices, speedup = frame_sample_indices(record.t_s, 15, 40)
    assert indices[0] == 0 and indices[-1] == record.t_s.size - 1
    assert np.all(np.diff(indices) > 0)
    assert speedup == pytest.approx((record.t_s[-1] - record.t_s[0]) * 15 / 39)


def test_drone_dot_is_where_the_record_puts_it(record: FlightRecord, gif_frames: list[np.ndarray]) -> None:
    transform = area_pixel_transform(record.areas[0], 320)
    indices, _ = frame_sample_indices(record.t_s, 15, 300)
    frame_then, frame_later = 15, 90  # t = 1 s and t = 6 s: drone 0 has moved half a circle away
    spot = transform.to_pixel_index(record.pos_m[indices[frame_then], 0])
    assert _pixel(gif_frames[frame_then], spot) == drone_rgb(0)
    later = _pixel(gif_frames[frame_later], spot)
    assert later not in {drone_rgb(d) for d in range(3)}


def test_crashed_drone_is_a_grey_cross_at_its_last_position(record: FlightRecord, gif_frames: list[np.ndarray]) -> None:
    transform = area_pixel_transform(record.areas[0], 320)
    indices, _ = frame_sample_indices(record.t_s, 15, 300)
    last_alive = np.flatnonzero(record.alive[:, CRASH_DRONE])[-1]
    spot = transform.to_pixel_index(record.pos_m[last_alive, CRASH_DRONE])
    before = int(np.flatnonzero(indices < last_alive)[-1])
    assert _pixel(gif_frames[-1], spot) == CRASH_RGB
    assert _pixel(gif_frames[before], spot) != CRASH_RGB


def test_obstacles_and_walls_have_their_role_colour(record: FlightRecord, gif_frames: list[np.ndarray]) -> None:
    area = record.areas[0]
    transform = area_pixel_transform(area, 320)
    cylinder_centre = np.add(area.origin_m, CYLINDER_OFFSET_M)
    box = next(s for s in area.shapes if isinstance(s, Box) and s.role == "obstacle")
    c, s = math.cos(BOX_YAW_RAD), math.sin(BOX_YAW_RAD)
    # Inside the yawed box, outside the same box without yaw: the rotation must be drawn.
    inside_only_if_rotated = np.add(box.center_m[:2], [0.35 * c - 0.1 * s, 0.35 * s + 0.1 * c])
    assert abs(inside_only_if_rotated[1] - box.center_m[1]) > BOX_HALF_M[1]
    north_wall = area.shapes[0]
    frame = gif_frames[0]
    assert _pixel(frame, transform.to_pixel_index(cylinder_centre)) == ROLE_FILL_RGB["obstacle"]
    assert _pixel(frame, transform.to_pixel_index(inside_only_if_rotated)) == ROLE_FILL_RGB["obstacle"]
    assert _pixel(frame, transform.to_pixel_index(np.array(north_wall.center_m))) == ROLE_FILL_RGB["boundary"]
    floor_point = np.array([1.8, 1.3])
    assert _pixel(frame, transform.to_pixel_index(floor_point)) == FLOOR_RGB


def test_box_corners_follow_yaw() -> None:
    box = Box((1.0, 2.0, 0.0), (2.0, 1.0, 0.5), math.pi / 2, "obstacle")
    corners = box_corners_xy(box)
    assert corners.shape == (4, 2)
    np.testing.assert_allclose(corners.min(axis=0), [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(corners.max(axis=0), [2.0, 4.0], atol=1e-12)


def test_pixel_transform_keeps_y_up_and_one_scale() -> None:
    area = _area(0, (0.0, 0.0))
    transform = area_pixel_transform(area, 400)
    (left, top), (right, bottom) = transform.to_px(np.array([[-2.0, 1.5], [2.0, -1.5]]))
    assert left < right and top < bottom
    assert (right - left) / (bottom - top) == pytest.approx(SIZE_M[0] / SIZE_M[1])
    assert 0 < left and right < 400 and top > transform.header_px and bottom < transform.height_px


def test_png_is_written(record: FlightRecord, tmp_path) -> None:
    path = render_trajectories_png(record, tmp_path / "plot.png", area=0)
    with Image.open(path) as png:
        assert png.format == "PNG"
        width, height = png.size
        assert width > 300 and height > 300
        assert len(png.convert("RGB").getcolors(maxcolors=1 << 20)) > 50


@pytest.mark.parametrize("render", [render_gif, render_trajectories_png])
def test_missing_area_or_empty_record_raises(record: FlightRecord, render, tmp_path) -> None:
    with pytest.raises(ValueError, match="area 7 does not exist"):
        render(record, tmp_path / "x", area=7)
    droneless = replace(record, areas=[*record.areas, _area(2, (12.0, 0.0))])
    with pytest.raises(ValueError, match="no drone in area 2"):
        render(droneless, tmp_path / "x", area=2)
    empty = replace(
        record,
        t_s=record.t_s[:0],
        pos_m=record.pos_m[:0],
        vel_m_s=record.vel_m_s[:0],
        alive=record.alive[:0],
    )
    with pytest.raises(ValueError, match="empty"):
        render(empty, tmp_path / "x", area=0)
    assert not (tmp_path / "x").exists()
