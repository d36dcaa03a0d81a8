"""Top-down drawing of the car on the road, for ``render_mode="rgb_array"`` and ``"human"``.

The static scene (road surface, edges, dashed centre line, start and finish lines) is drawn once on a matplotlib
Agg canvas and kept as a background; each frame restores it and draws only the moving artists (path, car body,
wheels, velocity arrow, text readout). Global frame of MODEL.md §1: x forward at the start, y to the left; the
default U-turn goes +x, turns left and comes back along -x at y = 20 m.

``human`` mode shows the same frames in a pyplot window (non-blocking) and ``draw`` returns None there.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Polygon

from .dynamics import ALPHA, BETA, SN, SS, STEER, V
from .params import Model
from .road import Road

WIDTH_PX, HEIGHT_PX, DPI = 640, 480, 80  # frame size [px]
MARGIN = 4.0  # [m] free space around the road in the view
OVERHANG = 0.8  # [m] body beyond each axle
WHEEL_LENGTH, WHEEL_WIDTH = 0.62, 0.22  # [m] drawn tyre footprint
ARROW_TIME = 0.25  # [s] the velocity arrow is V * ARROW_TIME long
READOUT_AT = (0.79, 0.985)  # axes coordinates of the readout's top-left corner
READOUT_LABELS = "t            s\nV            km/h\nbeta         deg\ndelta        deg"  # numbers go in columns 6-11

GRASS, ASPHALT, EDGE, CENTRE = "#cfe3c0", "#b8b8b8", "#202020", "#ffffff"
CAR, WHEEL, VELOCITY, PATH = "#d62728", "#1a1a1a", "#ff9f1c", "#1f50c8"


def _rectangle(x: float, y: float, heading: float, back: float, front: float, half_width: float) -> np.ndarray:
    """Corners (4, 2) of a rectangle from ``back`` to ``front`` along ``heading`` and +-half_width across it."""
    c, s = math.cos(heading), math.sin(heading)
    local = np.array([[-back, -half_width], [front, -half_width], [front, half_width], [-back, half_width]])
    return np.column_stack((x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]))


def _arrow(x: float, y: float, angle: float, length: float, head: float = 0.9, half_width: float = 0.12) -> np.ndarray:
    """Outline (7, 2) of an arrow from (x, y) pointing at ``angle``, total ``length`` [m]."""
    head = min(head, 0.6 * length)
    shaft = length - head
    local = np.array(
        [
            [0.0, -half_width],
            [shaft, -half_width],
            [shaft, -3 * half_width],
            [length, 0.0],
            [shaft, 3 * half_width],
            [shaft, half_width],
            [0.0, half_width],
        ]
    )
    c, s = math.cos(angle), math.sin(angle)
    return np.column_stack((x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]))


class Renderer:
    """Draws frames of one car on ``road``; ``draw(z, path, time)`` -> RGB uint8 (H, W, 3), or None if ``human``."""

    def __init__(self, road: Road, model: Model, human: bool = False) -> None:
        self.road, self.model, self.human = road, model, human
        veh = model.vehicle
        self._front, self._rear = veh.cg_to_front, veh.cg_to_rear  # a, b [m]
        self._half_width = veh.width / 2
        self._track_half = max(self._half_width - WHEEL_WIDTH, 0.0)  # wheel centres inside the body

        self.figure = Figure(figsize=(WIDTH_PX / DPI, HEIGHT_PX / DPI), dpi=DPI, facecolor=GRASS)
        self.canvas = FigureCanvasAgg(self.figure)
        self.ax = self.figure.add_axes((0.0, 0.0, 1.0, 1.0))
        self.ax.set_axis_off()
        self._draw_road()
        self._set_view()

        self._path = Line2D([], [], color=PATH, lw=1.5, zorder=4, animated=True)
        self._body = Polygon(np.zeros((4, 2)), closed=True, fc=CAR, ec="#5a0e0e", lw=1.0, zorder=5, animated=True)
        self._wheels = [
            Polygon(np.zeros((4, 2)), closed=True, fc=WHEEL, ec=WHEEL, lw=0.5, zorder=6, animated=True)
            for _ in range(4)
        ]  # rear left, rear right, front left, front right
        self._velocity = Polygon(
            np.zeros((7, 2)), closed=True, fc=VELOCITY, ec="#6b3d00", lw=0.5, zorder=7, animated=True
        )
        # the readout: labels and units are static (background), only the numbers are drawn per frame
        font: dict[str, Any] = {
            "family": "monospace",
            "fontsize": 11,
            "ha": "left",
            "va": "top",
            "transform": self.ax.transAxes,
        }
        self.ax.text(
            READOUT_AT[0],
            READOUT_AT[1],
            READOUT_LABELS,
            zorder=8,
            **font,
            bbox={"boxstyle": "round", "fc": "white", "ec": "0.5", "alpha": 0.85},
        )
        self._text = self.ax.text(READOUT_AT[0], READOUT_AT[1], "", zorder=9, animated=True, **font)
        self.ax.add_line(self._path)
        for patch in (self._body, *self._wheels, self._velocity):
            self.ax.add_patch(patch)
        self._moving = (self._path, self._body, *self._wheels, self._velocity, self._text)

        self.canvas.draw()  # the static scene, kept as the background of every frame
        self._background = self.canvas.copy_from_bbox(self.figure.bbox)

        self._window: Any = None
        if human:
            import matplotlib.pyplot as plt

            self._plt = plt
            self._window = plt.figure("uturn-gym", figsize=(WIDTH_PX / DPI, HEIGHT_PX / DPI), dpi=DPI)
            window_ax = self._window.add_axes((0.0, 0.0, 1.0, 1.0))
            window_ax.set_axis_off()
            self._image = window_ax.imshow(np.zeros((HEIGHT_PX, WIDTH_PX, 3), dtype=np.uint8))
            plt.show(block=False)

    # ------------------------------------------------------------------ static scene
    def _draw_road(self) -> None:
        road, ax = self.road, self.ax
        ss = np.linspace(0.0, road.length, max(int(road.length * 4), 200))
        left = road.to_global(ss, road.left_width + 0 * ss)
        right = road.to_global(ss, -road.right_width + 0 * ss)
        surface = np.vstack((np.column_stack(left), np.column_stack(right)[::-1]))
        ax.add_patch(Polygon(surface, closed=True, fc=ASPHALT, ec="none", zorder=1))
        ax.plot(*left, color=EDGE, lw=2.0, zorder=2)
        ax.plot(*right, color=EDGE, lw=2.0, zorder=2)
        centre_x, centre_y, _ = road.centre_line(ss)
        ax.plot(centre_x, centre_y, color=CENTRE, lw=1.2, ls=(0, (6, 6)), zorder=2)
        ends = np.array([-road.right_width, road.left_width])
        start = road.to_global(np.zeros(2), ends)
        finish = road.to_global(np.full(2, road.length), ends)
        ax.plot(*start, color="white", lw=3.0, zorder=3, solid_capstyle="butt")
        ax.plot(*finish, color="white", lw=4.0, zorder=3, solid_capstyle="butt")
        ax.plot(*finish, color="black", lw=4.0, ls=(0, (2, 2)), zorder=3, dash_capstyle="butt")
        for label, at in (("start", -1.0), ("finish", road.length + 1.0)):
            lx, ly = road.to_global(np.array([at]), np.array([road.left_width + 1.0]))
            ax.text(float(lx[0]), float(ly[0]), label, fontsize=9, ha="center", va="bottom", zorder=3)

    def _set_view(self) -> None:
        """Fixed equal-aspect view of the whole road plus MARGIN, widened to the frame's aspect ratio."""
        road = self.road
        ss = np.linspace(0.0, road.length, 400)
        points = [np.column_stack(road.to_global(ss, sn + 0 * ss)) for sn in (road.left_width, -road.right_width)]
        xy = np.vstack(points)
        (x0, y0), (x1, y1) = xy.min(axis=0) - MARGIN, xy.max(axis=0) + MARGIN
        aspect = WIDTH_PX / HEIGHT_PX
        if (x1 - x0) / (y1 - y0) > aspect:
            pad = ((x1 - x0) / aspect - (y1 - y0)) / 2
            y0, y1 = y0 - pad, y1 + pad
        else:
            pad = ((y1 - y0) * aspect - (x1 - x0)) / 2
            x0, x1 = x0 - pad, x1 + pad
        self.ax.set_xlim(x0, x1)
        self.ax.set_ylim(y0, y1)
        self.ax.set_aspect("equal", adjustable="box")

    # ------------------------------------------------------------------ per frame
    def pixel(self, x: float, y: float) -> tuple[float, float]:
        """(row, column) in the frame of the global point (x, y) [m]."""
        px, py = self.ax.transData.transform((x, y))
        return HEIGHT_PX - py, px

    def _update(self, z: np.ndarray, path: list[tuple[float, float]], time: float) -> None:
        ss, sn, alpha = float(z[SS]), float(z[SN]), float(z[ALPHA])
        speed, drift, steer = float(z[V]), float(z[BETA]), float(z[STEER])
        gx, gy, psi = self.road.centre_line(np.array([ss]))
        x, y = float(gx[0] - sn * math.sin(psi[0])), float(gy[0] + sn * math.cos(psi[0]))
        heading = float(psi[0]) + alpha
        c, s = math.cos(heading), math.sin(heading)

        self._body.set_xy(_rectangle(x, y, heading, self._rear + OVERHANG, self._front + OVERHANG, self._half_width))
        half = WHEEL_LENGTH / 2
        for i, (along, across) in enumerate(
            (
                (-self._rear, self._track_half),
                (-self._rear, -self._track_half),
                (self._front, self._track_half),
                (self._front, -self._track_half),
            )
        ):
            wx, wy = x + c * along - s * across, y + s * along + c * across
            wheel_heading = heading + (steer if i >= 2 else 0.0)
            self._wheels[i].set_xy(_rectangle(wx, wy, wheel_heading, half, half, WHEEL_WIDTH / 2))
        self._velocity.set_xy(_arrow(x, y, heading + drift, max(speed * ARROW_TIME, 0.3)))
        points = np.asarray(path, dtype=float).reshape(-1, 2)
        self._path.set_data(points[:, 0], points[:, 1])
        self._text.set_text(
            f"      {time:6.2f}\n      {speed * 3.6:6.1f}\n"
            f"      {math.degrees(drift):6.1f}\n      {math.degrees(steer):6.1f}"
        )

    def draw(self, z: np.ndarray, path: list[tuple[float, float]], time: float) -> np.ndarray | None:
        """Frame for state ``z`` (16,): the 14 states, steer delta [rad], torque gamma_t [m]; path so far; time [s]."""
        self._update(np.asarray(z, dtype=float), path, time)
        self.canvas.restore_region(self._background)
        for artist in self._moving:
            self.ax.draw_artist(artist)
        frame = np.asarray(self.canvas.buffer_rgba())[:, :, :3].copy()
        if self._window is None:
            return frame
        self._image.set_data(frame)
        self._window.canvas.draw_idle()
        self._plt.figure(self._window.number)  # pause() refreshes the active figure
        self._plt.pause(0.001)
        return None

    def close(self) -> None:
        if self._window is not None:
            self._plt.close(self._window)
            self._window = None


GHOST, GHOST_ALPHA = "#8a2be2", 0.45  # the second car: colour and opacity


class GhostRenderer(Renderer):
    """A :class:`Renderer` that also draws a second, translucent car and its path (e.g. the optimum as a ghost).

    ``draw(z, path, time, ghost=z2, ghost_path=path2)``; without ``ghost`` the frame is the plain Renderer's. The
    ghost is drawn under the car, placed by the same geometry, and ``label`` (if given) is a static caption in the
    bottom-left corner. Off-screen only (no ``human`` window).
    """

    def __init__(self, road: Road, model: Model, label: str | None = None, color: str = GHOST,
                 alpha: float = GHOST_ALPHA) -> None:
        super().__init__(road, model, human=False)
        self._ghost_body = Polygon(np.zeros((4, 2)), closed=True, fc=color, ec=color, lw=1.0, alpha=alpha, zorder=4.6,
                                   animated=True)
        self._ghost_wheels = [
            Polygon(np.zeros((4, 2)), closed=True, fc=WHEEL, ec=WHEEL, lw=0.5, alpha=alpha, zorder=4.7, animated=True)
            for _ in range(4)
        ]
        self._ghost_path = Line2D([], [], color=color, lw=1.5, ls=(0, (4, 3)), alpha=min(1.0, 2 * alpha), zorder=3.5,
                                  animated=True)
        self.ax.add_line(self._ghost_path)
        for patch in (self._ghost_body, *self._ghost_wheels):
            self.ax.add_patch(patch)
        self._ghosts = (self._ghost_path, self._ghost_body, *self._ghost_wheels)
        if label:
            self.ax.text(0.012, 0.015, label, transform=self.ax.transAxes, fontsize=10, ha="left", va="bottom",
                         zorder=8, bbox={"boxstyle": "round", "fc": "white", "ec": "0.5", "alpha": 0.85})
            self.canvas.draw()  # the caption becomes part of the background
            self._background = self.canvas.copy_from_bbox(self.figure.bbox)

    def draw(self, z: np.ndarray, path: list[tuple[float, float]], time: float,
             ghost: np.ndarray | None = None, ghost_path: list[tuple[float, float]] | None = None) -> np.ndarray:
        """Frame with the car at ``z`` (path so far ``path``) and, if given, the ghost at ``ghost``."""
        if ghost is not None:  # lay the ghost out with the car's own artists, then copy their outlines
            self._update(np.asarray(ghost, dtype=float), list(ghost_path or []), time)
            self._ghost_body.set_xy(self._body.get_xy())
            for mine, theirs in zip(self._ghost_wheels, self._wheels):
                mine.set_xy(theirs.get_xy())
            self._ghost_path.set_data(*self._path.get_data())
        self._update(np.asarray(z, dtype=float), path, time)
        self.canvas.restore_region(self._background)
        for artist in (*(self._ghosts if ghost is not None else ()), *self._moving):
            self.ax.draw_artist(artist)
        return np.asarray(self.canvas.buffer_rgba())[:, :, :3].copy()
