"""Published results of Tavernini et al. (2013), Table 4 (MODEL.md §10): the numbers we reproduce."""

from __future__ import annotations

#: Table 4: (tyre, layout) -> (manoeuvre time [s], exit speed [km/h]).
TABLE4: dict[tuple[int, str], tuple[float, float]] = {
    (1, "awd"): (6.140, 73.0), (1, "fwd"): (6.223, 70.0), (1, "rwd"): (6.510, 67.0),
    (2, "awd"): (7.375, 67.0), (2, "fwd"): (7.601, 57.0), (2, "rwd"): (8.094, 51.0),
    (3, "awd"): (7.400, 66.0), (3, "fwd"): (7.860, 55.0), (3, "rwd"): (8.369, 49.0),
    (4, "awd"): (7.850, 59.0), (4, "fwd"): (8.572, 50.0), (4, "rwd"): (9.215, 44.0),
}
TYRE_NUMBERS = (1, 2, 3, 4)
LAYOUT_NAMES = ("awd", "fwd", "rwd")  # the paper's column order
CELLS = tuple((t, lay) for t in TYRE_NUMBERS for lay in LAYOUT_NAMES)


def cell_name(tyre: int, layout: str) -> str:
    """The file and folder name of a cell (``tyre4_awd``): shipped optima, drivers, run folders, figures."""
    return f"tyre{int(tyre)}_{layout.lower()}"


def paper_time(tyre: int, layout: str) -> float:
    """Table 4 manoeuvre time [s] of a cell."""
    return TABLE4[(int(tyre), layout.lower())][0]


def paper_exit_speed(tyre: int, layout: str) -> float:
    """Table 4 exit speed [km/h] of a cell."""
    return TABLE4[(int(tyre), layout.lower())][1]
