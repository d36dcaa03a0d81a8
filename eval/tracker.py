"""The optimal-control drivers per cell: results/tracker.md.

    python -m eval.tracker                      # all 12 cells -> results/tracker.md
    python -m eval.tracker --cells 4-awd,1-fwd
    python -m eval.tracker --tune               # the search that chose uturn_env.ocp.tracker.TUNED (prints it)
    python -m eval.tracker --tune-mpc           # the search that chose uturn_env.ocp.mpc.TUNED_MPC (prints it)
    python -m eval.tracker --tune-nmpc          # the search that chose uturn_env.ocp.nmpc.TUNED_NMPC (prints it)
    python -m eval.tracker --tune-nmpc --cells 2-awd,2-rwd,4-rwd --tuning-starts 60
                                                # the same on 60 tuning starts (seeds 1000-1059) instead of 20
    python -m eval.tracker --tune-headroom --cells 2-rwd,4-rwd --tuning-starts 60
                                                # the search that chose uturn_env.ocp.headroom.TUNED_HEADROOM
    python -m eval.tracker --make-references    # solve the headroom references -> uturn_env/ocp/references/

Per cell: the OCP optimum, the env optimum replayed open loop (``env-optimum``), the tracker reference (the env
optimum, or where :data:`uturn_env.ocp.headroom.TUNED_HEADROOM` says so the env optimum with steer-rate headroom),
the TV-LQR of :mod:`uturn_env.ocp.tracker` (``lqr``) and the LTV-MPC of :mod:`uturn_env.ocp.mpc` (``ltv-mpc``), finish
rates only, and ``ocp-tracker``, the NMPC of :mod:`uturn_env.ocp.nmpc`, all three around the tracker reference;
``ocp-tracker`` from the nominal start (time, gap to the OCP optimum), from the leaderboard's 20 randomised starts
(``RANDOM_START``, seeds 0-19) and on the leaderboard's robustness set (:func:`uturn_env.robustness.robustness_set`,
50 runs: the same 20 randomised starts, 10 doubled starts, 8 model corners and 12 mixed cases with sensor noise),
run exactly as ``eval.leaderboard`` runs them; the finish rates of ``env-optimum``, ``lqr`` and ``ltv-mpc`` on the
same sets beside it; and the NMPC's control time per step: the wall time of one ``nmpc(obs)`` call (state from the
observation, prediction, linearisation, the QP), mean, 99th percentile and largest over all its calls in the
cell's 71 runs, one thread.
"""

from __future__ import annotations

import argparse
import itertools
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")

from eval.leaderboard import RANDOM_STARTS, cells_argument, robustness_runs  # noqa: E402
from eval.solve_ocp import write_atomic  # noqa: E402
from uturn_env import RANDOM_START, UTurnEnv  # noqa: E402
from uturn_env.evaluation import rollout  # noqa: E402
from uturn_env.ocp import ActionReplayDriver, load_env_optimum, load_optimum  # noqa: E402
from uturn_env.ocp.headroom import (  # noqa: E402
    STEER_LIMIT_GRID,
    TUNED_HEADROOM,
    reference_path,
    solve_headroom,
    steer_limit,
    tracker_reference,
)
from uturn_env.ocp.mpc import MPC_GRID, TUNED_MPC, make_mpc, mpc_settings  # noqa: E402
from uturn_env.ocp.nmpc import NMPC_GRID, make_nmpc, nmpc_settings  # noqa: E402
from uturn_env.ocp.tracker import (  # noqa: E402
    TUNED,
    TUNING_GRID,
    TUNING_SEEDS,
    grid_weights,
    linearise,
    make_tracker,
)
from uturn_env.robustness import robustness_set  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: The targets of ocp-tracker: nominal gap to the OCP optimum [%] at most, randomised starts finished at least.
NOMINAL_GAP_TARGET = 0.3
RANDOM_TARGET = 0.95


class _Timed:
    """Wraps a driver and records the wall time of every call."""

    def __init__(self, driver: Any) -> None:
        self.driver = driver
        self.times: list[float] = []

    def reset(self) -> None:
        getattr(self.driver, "reset", lambda: None)()

    def __call__(self, obs: Any) -> Any:
        started = time.perf_counter()
        action = self.driver(obs)
        self.times.append(time.perf_counter() - started)
        return action


def _finished(episodes: list[Any]) -> int:
    return sum(ep.finished for ep in episodes)


def evaluate(tyre: int, layout: str) -> dict[str, Any]:
    """The row of one cell (module docstring)."""
    optimum = load_optimum(tyre, layout).manoeuvre_time
    best = load_env_optimum(tyre, layout)
    env = UTurnEnv(tyre, layout)
    open_loop = ActionReplayDriver(best.actions)
    replayed = rollout(env, open_loop, seed=0)
    reference = tracker_reference(tyre, layout)
    started = time.perf_counter()
    linear = linearise(env, reference)
    tracker = make_nmpc(tyre, layout, reference, linear=linear)
    build = time.perf_counter() - started
    lqr = make_tracker(tyre, layout, reference, linear=linear)
    ltv = make_mpc(tyre, layout, reference, linear=linear)
    timed = _Timed(tracker)
    nominal = rollout(env, timed, seed=0)
    randoms = [rollout(env, timed, seed=seed, options=dict(RANDOM_START)) for seed in RANDOM_STARTS]
    cases = robustness_set()
    robust = robustness_runs(timed, tyre, layout, cases)
    open_randoms = [rollout(env, open_loop, seed=seed, options=dict(RANDOM_START)) for seed in RANDOM_STARTS]
    open_robust = robustness_runs(open_loop, tyre, layout, cases)
    lqr_randoms = [rollout(env, lqr, seed=seed, options=dict(RANDOM_START)) for seed in RANDOM_STARTS]
    lqr_robust = robustness_runs(lqr, tyre, layout, cases)
    ltv_randoms = [rollout(env, ltv, seed=seed, options=dict(RANDOM_START)) for seed in RANDOM_STARTS]
    ltv_robust = robustness_runs(ltv, tyre, layout, cases)
    return {
        "ocp": optimum, "env": replayed.time if replayed.finished else float("nan"),
        "reference": reference.manoeuvre_time, "steer_limit": steer_limit(tyre, layout),
        "tracker": nominal.time if nominal.finished else float("nan"), "termination": nominal.termination,
        "random": _finished(randoms), "robust": _finished(robust), "cases": len(cases),
        "env_random": _finished(open_randoms), "env_robust": _finished(open_robust),
        "lqr_random": _finished(lqr_randoms), "lqr_robust": _finished(lqr_robust),
        "ltv_random": _finished(ltv_randoms), "ltv_robust": _finished(ltv_robust),
        "settings": tracker.settings, "qp_failures": tracker.failures,
        "mean_us": 1e6 * sum(timed.times) / len(timed.times), "max_us": 1e6 * max(timed.times),
        "p99_us": 1e6 * float(np.percentile(timed.times, 99)),
        "calls": len(timed.times), "build_s": build,
    }


def _gap(time_s: float, optimum: float) -> float:
    return 100.0 * (time_s / optimum - 1.0)


def markdown(rows: dict[tuple[int, str], dict[str, Any]], load: tuple[float, float], command: str) -> str:
    n_random = len(RANDOM_STARTS)
    lines = [
        "# Optimal-control drivers per cell",
        "",
        f"Generated by `{command}`. Times in s, gaps to the OCP optimum in %. `env-optimum`: the shipped env "
        "optimum replayed open loop; reference: what the trackers track, the env optimum solved with the steer "
        "command within +-limit (`uturn_env.ocp.headroom`, limit per cell from `TUNED_HEADROOM`, chosen on "
        "randomised starts with seeds from 1000 on; 1: the env optimum itself), replayed open loop from the nominal "
        "start; `lqr`: the TV-LQR around it (`uturn_env.ocp.tracker`, weights `TUNED`, chosen "
        "on seeds 1000-1019); `ltv-mpc`: the LTV-MPC around it (`uturn_env.ocp.mpc`: the LQR's linearisation along "
        "the reference, horizon and speed cap per cell from `TUNED_MPC`); `ocp-tracker`: the NMPC around the same "
        "reference (`uturn_env.ocp.nmpc`: at every step the shifted plan is driven through the env's step, the "
        "step linearised along that prediction, one condensed QP with the LQR's weights, its Riccati matrix as the "
        "terminal cost, the road edges of both axles soft, the action bounds hard; horizon N [steps] and the factor "
        "on the LQR's weight on V per cell from `TUNED_NMPC`, chosen on seeds 1000-1019, 1000-1059 where those "
        "did not tell the settings apart). random: "
        "finished of the leaderboard's "
        f"{n_random} randomised starts (seeds 0-19); robustness: finished of the leaderboard's robustness set "
        "(`uturn_env.robustness.robustness_set`); both as `eval.leaderboard` runs them. Control time: the wall time "
        "of one `ocp-tracker(obs)` call (state from the observation, the prediction, its linearisation, the QP), "
        "mean, 99th percentile and largest over all its calls in the cell, one thread; QP fail: calls whose QP the "
        "solver did not solve (those keep the shifted plan); build: the reference's linearisation and Riccati "
        "recursion (terminal cost) and the NMPC's functions, once per cell. 1-minute load average of this "
        f"{os.cpu_count()}-core machine at the start and end of the run: {load[0]:.2f}, {load[1]:.2f}.",
        "",
        f"Targets: nominal gap <= +{NOMINAL_GAP_TARGET} %, random >= {RANDOM_TARGET:.0%}; a cell that misses one is "
        "marked **no**.",
        "",
        "| cell | OCP | env-optimum (gap) | reference (gap) / steer limit | ocp-tracker nominal (gap) | "
        "nominal target | env-optimum random / "
        "robustness | lqr random / robustness | ltv-mpc random / robustness | ocp-tracker random | random target | "
        "ocp-tracker robustness | N / speed weight | control time mean / p99 / max [ms] | QP fail | build [s] |",
        "|---|---:|---:|---:|---:|:---:|---:|---:|---:|---:|:---:|---:|:---:|---:|---:|---:|",
    ]
    for (tyre, layout), r in rows.items():
        cases = r["cases"]
        ok_nominal = r["tracker"] == r["tracker"] and _gap(r["tracker"], r["ocp"]) <= NOMINAL_GAP_TARGET
        ok_random = r["random"] >= RANDOM_TARGET * n_random
        nominal = (f"{r['tracker']:.4f} ({_gap(r['tracker'], r['ocp']):+.3f})" if r["tracker"] == r["tracker"]
                   else f"DNF ({r['termination']})")
        lines.append(f"| {tyre}-{layout} | {r['ocp']:.4f} | {r['env']:.4f} ({_gap(r['env'], r['ocp']):+.3f}) | "
                     f"{r['reference']:.4f} ({_gap(r['reference'], r['ocp']):+.3f}) / {r['steer_limit']:g} | "
                     f"{nominal} | {'yes' if ok_nominal else '**no**'} | {r['env_random']}/{n_random} / "
                     f"{r['env_robust']}/{cases} | {r['lqr_random']}/{n_random} / {r['lqr_robust']}/{cases} | "
                     f"{r['ltv_random']}/{n_random} / {r['ltv_robust']}/{cases} | "
                     f"{r['random']}/{n_random} | {'yes' if ok_random else '**no**'} | {r['robust']}/{cases} | "
                     f"{r['settings'].horizon} / {r['settings'].speed_weight:g} | {r['mean_us'] / 1e3:.2f} / "
                     f"{r['p99_us'] / 1e3:.2f} / "
                     f"{r['max_us'] / 1e3:.1f} | {r['qp_failures']}/{r['calls']} | {r['build_s']:.2f} |")
    total = list(rows.values())
    met = sum(r["tracker"] == r["tracker"] and _gap(r["tracker"], r["ocp"]) <= NOMINAL_GAP_TARGET
              and r["random"] >= RANDOM_TARGET * n_random for r in total)
    lqr_met = sum(r["lqr_random"] >= RANDOM_TARGET * n_random for r in total)
    ltv_met = sum(r["ltv_random"] >= RANDOM_TARGET * n_random for r in total)
    lines += ["", f"Cells meeting both targets: {met}/{len(total)} (random target with the LQR: {lqr_met}/"
              f"{len(total)}, with the LTV-MPC: {ltv_met}/{len(total)}). Control time over all cells: 99th "
              "percentile of the cells' calls at most "
              f"{max(r['p99_us'] for r in total) / 1e3:.2f} ms, largest single call "
              f"{max(r['max_us'] for r in total) / 1e3:.1f} ms (the control period is 50 ms; the largest calls are "
              "the process being descheduled on the loaded machine, see the load average)."]
    return "\n".join(lines) + "\n"


def tuning_seeds(starts: int = len(TUNING_SEEDS)) -> tuple[int, ...]:
    """The first ``starts`` tuning seeds: TUNING_SEEDS (1000-1019) and, beyond 20, the seeds after them."""
    if isinstance(starts, bool) or not isinstance(starts, int) or starts < 1:
        raise ValueError(f"the number of tuning starts must be an integer >= 1, got {starts!r}")
    return tuple(range(TUNING_SEEDS[0], TUNING_SEEDS[0] + starts))


def _grid_search(cells: list[tuple[int, str]], points: Any, make: Any, table: dict[tuple[int, str], Any],
                 name: str, verbose: bool = False, seeds: tuple[int, ...] = TUNING_SEEDS) -> dict[tuple[int, str], Any]:
    """For each cell the first of ``points`` whose driver ``make(tyre, layout, reference, linear, point)`` finishes
    the most randomised starts of ``seeds``; says where the shipped ``table`` (named ``name``) differs."""
    chosen = {}
    for tyre, layout in cells:
        reference = load_env_optimum(tyre, layout)
        env = UTurnEnv(tyre, layout)
        linear = linearise(env, reference)
        best: tuple[int, Any] = (-1, ())
        for point in points:
            driver = make(tyre, layout, reference, linear, point)
            finished = sum(rollout(env, driver, seed=seed, options=dict(RANDOM_START)).finished for seed in seeds)
            if verbose:
                print(f"  {tyre}-{layout} {point}: {finished}/{len(seeds)}", flush=True)
            if finished > best[0]:
                best = (finished, point)
            if finished == len(seeds):  # no later point can finish more
                break
        chosen[(tyre, layout)] = best[1]
        has = table.get((tyre, layout))
        shipped = "" if has == best[1] else f" ({name} has {has})"
        print(f"{tyre}-{layout}: {best[1]} finishes {best[0]}/{len(seeds)}{shipped}", flush=True)
    return chosen


def tune(cells: list[tuple[int, str]], seeds: tuple[int, ...] = TUNING_SEEDS
         ) -> dict[tuple[int, str], tuple[float, ...]]:
    """For each cell the first point of TUNING_GRID with the most finished starts of ``seeds``."""
    return _grid_search(cells, list(itertools.product(*TUNING_GRID)),
                        lambda t, lay, ref, lin, point: make_tracker(t, lay, ref, grid_weights(*point), lin),
                        TUNED, "TUNED", seeds=seeds)


def tune_mpc(cells: list[tuple[int, str]], seeds: tuple[int, ...] = TUNING_SEEDS
             ) -> dict[tuple[int, str], tuple[Any, ...]]:
    """For each cell the first point of MPC_GRID with the most finished starts of ``seeds``."""
    return _grid_search(cells, MPC_GRID,
                        lambda t, lay, ref, lin, point: make_mpc(t, lay, ref, settings=mpc_settings(t, lay, point),
                                                                 linear=lin),
                        TUNED_MPC, "TUNED_MPC", verbose=True, seeds=seeds)


def tune_nmpc(cells: list[tuple[int, str]], seeds: tuple[int, ...] = TUNING_SEEDS
              ) -> dict[tuple[int, str], tuple[int, float]]:
    """For each cell the first point (horizon, speed weight) of NMPC_GRID with the most finished starts of
    ``seeds`` (around the cell's tracker reference)."""
    in_use = {cell: (settings.horizon, settings.speed_weight)
              for cell in cells for settings in [nmpc_settings(*cell)]}
    return _grid_search(cells, NMPC_GRID,
                        lambda t, lay, ref, lin, point: make_nmpc(t, lay, settings=nmpc_settings(t, lay, point)),
                        in_use, "TUNED_NMPC (or the defaults)", verbose=True, seeds=seeds)


def tune_headroom(cells: list[tuple[int, str]], seeds: tuple[int, ...] = TUNING_SEEDS) -> dict[tuple[int, str], float]:
    """For each cell the first steer limit of STEER_LIMIT_GRID whose ocp-tracker (the NMPC with the cell's
    TUNED_NMPC) finishes the most randomised starts of ``seeds``; the shipped limit is kept where it ties with that
    (a tie is no evidence for a change)."""
    chosen = {}
    for tyre, layout in cells:
        env = UTurnEnv(tyre, layout)
        results: dict[float, int] = {}
        for limit in STEER_LIMIT_GRID:
            reference = tracker_reference(tyre, layout, limit)
            driver = make_nmpc(tyre, layout, reference, linear=linearise(env, reference))
            results[limit] = sum(rollout(env, driver, seed=seed, options=dict(RANDOM_START)).finished
                                 for seed in seeds)
            print(f"  {tyre}-{layout} steer limit {limit:g}: reference {reference.manoeuvre_time:.4f} s, "
                  f"{results[limit]}/{len(seeds)}", flush=True)
        most = max(results.values())
        shipped = steer_limit(tyre, layout)
        best = shipped if results.get(shipped) == most else next(k for k, v in results.items() if v == most)
        chosen[(tyre, layout)] = best
        note = "" if shipped == best else f" (TUNED_HEADROOM has {shipped:g})"
        print(f"{tyre}-{layout}: {best:g} finishes {most}/{len(seeds)}{note}", flush=True)
    return chosen


def make_references(cells: list[tuple[int, str]]) -> None:
    """Solve and store the headroom reference of every cell of ``cells`` in TUNED_HEADROOM."""
    for tyre, layout in cells:
        if (tyre, layout) not in TUNED_HEADROOM:
            continue
        limit = TUNED_HEADROOM[(tyre, layout)]
        result = solve_headroom(tyre, layout, limit)
        path = reference_path(tyre, layout, limit)
        path.parent.mkdir(parents=True, exist_ok=True)
        result.save(path)
        print(f"{tyre}-{layout} steer limit {limit:g}: {result.manoeuvre_time:.4f} s ({result.wall_time:.0f} s) "
              f"-> {path}", flush=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cells", default="all", help="e.g. 4-awd,1-fwd (default: all)")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "tracker.md")
    parser.add_argument("--tune", action="store_true", help="rerun the search for TUNED and print it")
    parser.add_argument("--tune-mpc", action="store_true", help="rerun the search for TUNED_MPC and print it")
    parser.add_argument("--tune-nmpc", action="store_true", help="rerun the search for TUNED_NMPC and print it")
    parser.add_argument("--tune-headroom", action="store_true",
                        help="rerun the search for uturn_env.ocp.headroom.TUNED_HEADROOM and print it")
    parser.add_argument("--tuning-starts", type=int, default=len(TUNING_SEEDS),
                        help="randomised starts of the --tune* searches: seeds 1000 on (default 20)")
    parser.add_argument("--make-references", action="store_true",
                        help="solve the headroom references of TUNED_HEADROOM's cells and store them")
    args = parser.parse_args(argv)
    cells = cells_argument(parser, args.cells)
    try:
        seeds = tuning_seeds(args.tuning_starts)
    except ValueError as err:
        parser.error(str(err))
    if args.tune:
        print(tune(cells, seeds))
        return
    if args.tune_mpc:
        print(tune_mpc(cells, seeds))
        return
    if args.tune_nmpc:
        print(tune_nmpc(cells, seeds))
        return
    if args.tune_headroom:
        print(tune_headroom(cells, seeds))
        return
    if args.make_references:
        make_references(cells)
        return
    load_start = os.getloadavg()[0]
    rows = {}
    for cell in cells:
        rows[cell] = evaluate(*cell)
        r = rows[cell]
        print(f"{cell[0]}-{cell[1]}: env {r['env']:.4f}, tracker {r['tracker']:.4f} ({r['termination']}), random "
              f"{r['random']}/{len(RANDOM_STARTS)} (lqr {r['lqr_random']}, ltv-mpc {r['ltv_random']}), robustness "
              f"{r['robust']}/{r['cases']}, "
              f"{r['mean_us']:.0f} us/step", flush=True)
    command = "python -m eval.tracker" + ("" if args.cells == "all" else f" --cells {args.cells}")
    write_atomic(args.out, markdown(rows, (load_start, os.getloadavg()[0]), command))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
