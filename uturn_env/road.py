"""Road geometry in curvilinear coordinates: piecewise-constant curvature K(ss), widths, finish.

The default is the U-turn of MODEL.md §7: 30 m straight, a 180 deg left arc of radius 10 m, 30 m straight, 10 m wide.
Any open road made of straights and arcs is ``Road(segments=((length, curvature), ...), ...)``; the physics only
ever sees K(ss).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from .backend import NUMPY


@dataclass(frozen=True)
class Road:
    """An open road of consecutive constant-curvature segments."""

    segments: tuple[tuple[float, float], ...]  # ((length [m], curvature [1/m], > 0 = left), ...)
    left_width: float = 5.0  # [m] Lw, centre line -> left edge
    right_width: float = 5.0  # [m] Rw, centre line -> right edge
    name: str = "custom"

    def __post_init__(self) -> None:
        if len(self.segments) == 0:
            raise ValueError("Road.segments must hold at least one (length, curvature) pair")
        for i, seg in enumerate(self.segments):
            if len(seg) != 2 or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in seg):
                raise ValueError(f"Road.segments[{i}] must be a finite (length, curvature) pair, got {seg!r}")
            length, curv = seg
            if length <= 0:
                raise ValueError(f"Road.segments[{i}] length must be > 0 m, got {length!r}")
            if curv != 0 and 1.0 / abs(curv) <= max(self.left_width, self.right_width):
                raise ValueError(f"Road.segments[{i}] radius 1/|K| = {1 / abs(curv):.3g} m must exceed the road "
                                 f"half-width; got curvature {curv!r}")
        for name in ("left_width", "right_width"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"Road.{name} must be a finite number > 0 m, got {value!r}")

    @cached_property
    def length(self) -> float:
        """[m] distance along the centre line from start to finish."""
        return float(sum(length for length, _ in self.segments))

    @cached_property
    def breakpoints(self) -> tuple[float, ...]:
        """[m] the ss values where the curvature jumps (segment ends, finish excluded)."""
        ends = np.cumsum([length for length, _ in self.segments])
        return tuple(float(e) for e in ends[:-1])

    def curvature(self, ss: Any, ops: Any = NUMPY) -> Any:
        """K(ss) [1/m]; segment i holds on [start_i, end_i). Before the start: first K; past the finish: last K."""
        k = self._jumps[0] + 0.0 * ss
        for s_jump, change in self._jumps[1]:
            k = k + change * ops.heaviside(ss - s_jump)
        return k

    @cached_property
    def _jumps(self) -> tuple[float, tuple[tuple[float, float], ...]]:
        curvatures = [float(c) for _, c in self.segments]
        changes = tuple((s, after - before) for s, before, after in
                        zip(self.breakpoints, curvatures[:-1], curvatures[1:]) if after != before)
        return curvatures[0], changes

    def centre_line(self, ss: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Global (x, y, heading) of the centre line at ss [m]: start at the origin heading +x."""
        ss = np.asarray(ss, dtype=float)
        x, y, psi = np.zeros_like(ss), np.zeros_like(ss), np.zeros_like(ss)
        x0 = y0 = psi0 = 0.0
        start = 0.0
        for i, (length, k) in enumerate(self.segments):
            last = i == len(self.segments) - 1
            mask = (ss >= start) & ((ss < start + length) | last) if i else (ss < start + length) | last
            d = ss[mask] - start
            if k == 0:
                x[mask], y[mask], psi[mask] = x0 + d * math.cos(psi0), y0 + d * math.sin(psi0), psi0
            else:
                x[mask] = x0 + (np.sin(psi0 + k * d) - math.sin(psi0)) / k
                y[mask] = y0 - (np.cos(psi0 + k * d) - math.cos(psi0)) / k
                psi[mask] = psi0 + k * d
            if k == 0:
                x0, y0 = x0 + length * math.cos(psi0), y0 + length * math.sin(psi0)
            else:
                x0 = x0 + (math.sin(psi0 + k * length) - math.sin(psi0)) / k
                y0 = y0 - (math.cos(psi0 + k * length) - math.cos(psi0)) / k
                psi0 = psi0 + k * length
            start += length
        return x, y, psi

    def to_global(self, ss: np.ndarray, sn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Global (x, y) of points at distance ss along and sn to the left of the centre line."""
        x, y, psi = self.centre_line(ss)
        sn = np.asarray(sn, dtype=float)
        return x - sn * np.sin(psi), y + sn * np.cos(psi)


def u_turn(straight: float = 30.0, radius: float = 10.0, width: float = 10.0) -> Road:
    """The paper's U-turn (MODEL.md §7): straight, 180 deg left arc on the centre line, straight."""
    return Road(segments=((straight, 0.0), (math.pi * radius, 1.0 / radius), (straight, 0.0)),
                left_width=width / 2, right_width=width / 2, name="u-turn")


U_TURN = u_turn()
