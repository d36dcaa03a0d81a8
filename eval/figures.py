"""Paper-style figures of the shipped optima: results/figures/ocp_tyre{T}.png, one per surface.

    python -m eval.figures

Each figure: the three layouts' paths on the road (top), and speed V, steer delta, drift beta and the practical
lateral slips lambda_R, lambda_F (eqs. 12-13) against the distance along the road ss.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from uturn_env import ocp  # noqa: E402
from uturn_env.backend import NUMPY  # noqa: E402
from uturn_env.dynamics import wheel_velocities  # noqa: E402
from uturn_env.files import atomic_path  # noqa: E402
from uturn_env.params import TYRES, make_model  # noqa: E402
from uturn_env.road import U_TURN  # noqa: E402
from uturn_env.tyre import practical_slips  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
COLOURS = {"awd": "tab:green", "fwd": "tab:blue", "rwd": "tab:red"}


def lateral_slips(result: ocp.OCPResult) -> tuple[np.ndarray, np.ndarray]:
    """Practical lateral slips (lambda_R, lambda_F) [rad] along the solution."""
    model = make_model(int(result.tyre), result.layout)
    x = [result.states[:, i] for i in range(result.states.shape[1])]
    vx_r, vy_r, vx_f, vy_f = wheel_velocities(x, result.steer, model, NUMPY)
    _, lam_r = practical_slips(vx_r, vy_r, vx_r, NUMPY)
    _, lam_f = practical_slips(vx_f, vy_f, vx_f, NUMPY)
    return lam_r, lam_f


def figure(tyre: int, out: Path) -> Path:
    fig = plt.figure(figsize=(11, 12))
    grid = fig.add_gridspec(4, 2, height_ratios=[1.6, 1, 1, 1])
    ax_road = fig.add_subplot(grid[0, :])
    ss = np.linspace(0, U_TURN.length, 400)
    for sn in (U_TURN.left_width, -U_TURN.right_width):
        ax_road.plot(*U_TURN.to_global(ss, np.full_like(ss, sn)), "k-", lw=1.5)
    ax_road.plot(*U_TURN.to_global(ss, np.zeros_like(ss)), "k--", lw=0.6)
    names = ("V [km/h]", "steer delta [deg]", "drift beta [deg]", "lambda_R [deg]", "lambda_F [deg]",
             "torque gamma_t [m]")
    axes = {name: fig.add_subplot(grid[1 + i // 2, i % 2]) for i, name in enumerate(names)}
    for layout, colour in COLOURS.items():
        r = ocp.load_optimum(tyre, layout)
        label = f"{layout.upper()}  {r.manoeuvre_time:.3f} s (paper {ocp.PAPER_TABLE4[(tyre, layout)][0]:.3f} s)"
        x, y = U_TURN.to_global(r.ss, r.state("sn"))
        ax_road.plot(x, y, color=colour, lw=1.8, label=label)
        lam_r, lam_f = lateral_slips(r)
        curves = (3.6 * r.state("V"), np.degrees(r.steer), np.degrees(r.state("beta")), np.degrees(lam_r),
                  np.degrees(lam_f), r.torque)
        for ax, values in zip(axes.values(), curves):
            ax.plot(r.ss, values, color=colour, lw=1.3, label=layout.upper())
    ax_road.set_aspect("equal")
    ax_road.set_xlabel("x [m]")
    ax_road.set_ylabel("y [m]")
    ax_road.legend(loc="lower left", fontsize=9)
    ax_road.set_title(f"Minimum-time U-turn, tyre {tyre} ({TYRES[tyre].name})")
    for name, ax in axes.items():
        for edge in U_TURN.breakpoints:
            ax.axvline(edge, color="0.6", lw=0.6, ls=":")
        ax.set_ylabel(name)
        ax.set_xlabel("ss [m]")
        ax.grid(alpha=0.3)
    axes["V [km/h]"].legend(fontsize=8)
    fig.tight_layout()
    path = out / f"ocp_tyre{tyre}.png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=90)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "figures")
    args = parser.parse_args(argv)
    for tyre in (1, 2, 3, 4):
        print(f"wrote {figure(tyre, args.out)}")


if __name__ == "__main__":
    main()
