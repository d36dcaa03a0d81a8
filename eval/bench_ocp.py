"""Solve-time benchmark of the OCP: results/bench_ocp.md.

    python -m eval.bench_ocp                    # IPOPT+MUMPS and FATROP side by side, then IPOPT cold per cell
    python -m eval.bench_ocp --no-cold          # the side-by-side chains only

In one process, on the default mesh (60 intervals, Radau degree 3):

1. the 12-cell chain as ``python -m eval.solve_ocp --all`` solves it (``ocp.solve_all``: dry AWD cold, every other
   cell warm-started from the neighbour ``ocp.WARM_FROM`` names), from an empty build cache, once per solver and
   ``--repeats`` times, the solvers alternating so that both see the same machine load: its total includes every
   NLP build. The solvers: IPOPT with MUMPS (the shipped one, :mod:`uturn_env.ocp.transcription`) and FATROP
   (CasADi's ``nlpsol(..., "fatrop")`` with ``structure_detection="auto"``) on the same NLP, its constraints
   reordered stage by stage with the gap-closing (continuity) rows first, as FATROP's structure detection needs;
   same tolerance, iteration limit and initial barrier parameter. The ratios FATROP / IPOPT are of the same run;
2. (``--cold``, default) each cell cold with IPOPT (``ocp.solve_cold``: coarse mesh from the friction guess, then
   the final mesh), the NLPs already built.

Times are wall-clock seconds of one solver process, one thread. The mesh-convergence check (doubled mesh) is in
results/table4.md (``python -m eval.solve_ocp --mesh-check``).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

from eval.solve_ocp import write_atomic  # noqa: E402
from uturn_env import ocp  # noqa: E402
from uturn_env.ocp import transcription  # noqa: E402
from uturn_env.ocp.result import N_OCP  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SOLVERS = ("ipopt", "fatrop")
#: Two optima are the same when their manoeuvre times differ by at most this share.
SAME_OPTIMUM = 1e-4


class _FatropSolver:
    """FATROP's nlpsol as :func:`uturn_env.ocp.solve` calls the IPOPT one: its constraints in FATROP's order
    (``rows``), and its stats' ``success`` reported as IPOPT's ``return_status``."""

    def __init__(self, solver: Any, rows: list[int]) -> None:
        self.solver, self.rows = solver, rows

    def __call__(self, **kwargs: Any) -> Any:
        return self.solver(**kwargs)

    def stats(self) -> dict[str, Any]:
        stats = dict(self.solver.stats())
        stats["return_status"] = "Solve_Succeeded" if stats.get("success") else f"fatrop: {stats.get('return_status')}"
        return stats


def _stage_order(n_intervals: int, degree: int, size: int) -> list[int]:
    """The constraint rows of :func:`uturn_env.ocp.transcription._build` reordered per interval: the continuity
    rows (x_{k+1} - x_end) first, then the interval's path and collocation rows; the final path rows last."""
    path = 4
    rows: list[int] = []
    at = 0
    for _ in range(n_intervals):
        block = path + degree * (N_OCP + path)
        rows += list(range(at + block, at + block + N_OCP)) + list(range(at, at + block))
        at += block + N_OCP
    rows += list(range(at, at + path))
    if sorted(rows) != list(range(size)):
        raise RuntimeError("the NLP's constraint layout is not the one _stage_order assumes")
    return rows


def _fatrop_build(original: Any) -> Any:
    """A stand-in for ``transcription._build`` that builds the same NLP and solves it with FATROP."""
    import casadi as ca

    def build(road: Any, limits: Any, guards: Any, edges: Any, degree: int, kind: str, rate_penalty: float,
              options: dict[str, Any], verbose: bool) -> Any:
        started = time.perf_counter()
        captured: dict[str, Any] = {}
        nlpsol = ca.nlpsol

        def capture(name: str, plugin: str, nlp: dict[str, Any], opts: dict[str, Any]) -> Any:
            captured["nlp"] = nlp
            return None  # the IPOPT solver is not built

        ca.nlpsol = capture  # type: ignore[assignment]
        try:
            built = original(road, limits, guards, edges, degree, kind, rate_penalty, options, verbose)
        finally:
            ca.nlpsol = nlpsol
        nlp = captured["nlp"]
        rows = _stage_order(len(edges) - 1, degree, built.lbg.size)
        lbg, ubg = built.lbg[rows], built.ubg[rows]
        fatrop_options = {"tol": options.get("tol", 1e-8), "max_iter": int(options.get("max_iter", 1000)),
                          "print_level": 5 if verbose else 0}
        if "mu_init" in options:
            fatrop_options["mu_init"] = options["mu_init"]
        solver = nlpsol("uturn_ocp_fatrop", "fatrop", {**nlp, "g": nlp["g"][rows]},
                        {"expand": True, "structure_detection": "auto", "equality": [bool(v) for v in lbg == ubg],
                         "fatrop": fatrop_options, "print_time": verbose})
        return replace(built, solver=_FatropSolver(solver, rows), lbg=lbg, ubg=ubg,
                       build_time=time.perf_counter() - started)

    return build


def run_chain(solver: str, **kwargs: Any) -> tuple[float, dict[tuple[int, str], tuple[ocp.OCPResult, float]]]:
    """``ocp.solve_all`` from an empty build cache with ``solver``: total wall time, and per cell its result and
    wall time (the first cell's includes the builds)."""
    original = transcription._build
    if solver == "fatrop":
        transcription._build = _fatrop_build(original)  # type: ignore[assignment]
    ocp.clear_cache()
    chain: dict[tuple[int, str], tuple[ocp.OCPResult, float]] = {}
    clock = [time.perf_counter()]

    def on_result(result: ocp.OCPResult) -> None:
        now = time.perf_counter()
        chain[(int(result.tyre), result.layout)] = (result, now - clock[0])
        print(f"{solver} chain {result.tyre}{result.layout}: {now - clock[0]:.1f} s, {result.iterations} it, "
              f"{result.status}, {result.manoeuvre_time:.5f} s", flush=True)
        clock[0] = now

    try:
        started = time.perf_counter()
        ocp.solve_all(on_result=on_result, **kwargs)
        total = time.perf_counter() - started
    finally:
        transcription._build = original  # type: ignore[assignment]
        ocp.clear_cache()
    return total, chain


def _share_text(runs: list[tuple[float, dict[tuple[int, str], tuple[ocp.OCPResult, float]]]]) -> str:
    """Median (min-max) share of NLP function evaluations in the solver CPU time of the warm cells of ``runs``."""
    shares = [result.function_cpu_time / result.solver_cpu_time for _, chain in runs for cell, (result, _) in
              chain.items() if cell != ocp.CHAIN[0] and result.solver_cpu_time > 0]
    if not shares:
        return "(not measured)"
    return f"{100 * statistics.median(shares):.0f} % (median; {100 * min(shares):.0f}-{100 * max(shares):.0f} %)"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "bench_ocp.md")
    parser.add_argument("--mesh", type=int, default=60)
    parser.add_argument("--degree", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=2, help="chains per solver, alternating (default 2)")
    parser.add_argument("--cold", action=argparse.BooleanOptionalAction, default=True,
                        help="also time every cell cold with IPOPT (default: yes)")
    args = parser.parse_args(argv)
    kwargs = {"mesh": args.mesh, "degree": args.degree}
    load_start = os.getloadavg()[0]
    runs: dict[str, list[tuple[float, dict[tuple[int, str], tuple[ocp.OCPResult, float]]]]] = {s: [] for s in SOLVERS}
    for _ in range(args.repeats):
        for solver in SOLVERS:
            runs[solver].append(run_chain(solver, **kwargs))
    shipped = {cell: ocp.load_optimum(*cell).manoeuvre_time for cell in ocp.CHAIN}

    def summary(solver: str) -> dict[str, Any]:
        best = min(runs[solver], key=lambda run: run[0])
        walls = [chain[cell][1] for _, chain in runs[solver] for cell in ocp.CHAIN[1:]]
        times = {cell: result.manoeuvre_time for cell, (result, _) in best[1].items()}
        return {"totals": [run[0] for run in runs[solver]], "best": best, "warm_median": statistics.median(walls),
                "warm_max": max(walls), "times": times,
                "failed": [f"{c[0]}{c[1]}" for c, (r, _) in best[1].items() if not r.success],
                "worst_gap": max(abs(times[c] / shipped[c] - 1.0) for c in ocp.CHAIN)}

    sums = {solver: summary(solver) for solver in SOLVERS}
    base, new = sums["ipopt"], sums["fatrop"]
    same = new["worst_gap"] <= SAME_OPTIMUM and not new["failed"]
    head = ["# OCP solve times", "",
            f"Generated by `python -m eval.bench_ocp{'' if args.cold else ' --no-cold'}` on "
            f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, one solver process, one thread "
            f"(1-minute load average of the machine at the start and the end of the run: {load_start:.2f}, "
            f"{os.getloadavg()[0]:.2f}). Mesh {args.mesh} intervals, Radau degree {args.degree}. Wall-clock seconds; "
            "the tyre, layout and vehicle are NLP parameters, so one NLP build per mesh serves all 12 cells.", "",
            "## IPOPT+MUMPS against FATROP, side by side", "",
            f"`ocp.solve_all` from an empty build cache (the chain of `python -m eval.solve_ocp --all`, builds "
            f"included), {args.repeats} chains per solver alternating in this run; FATROP on the same NLP (CasADi "
            "`nlpsol(..., \"fatrop\")`, `structure_detection=\"auto\"`, the constraints reordered with each "
            "interval's continuity rows first), the same tolerance and iteration limit. Warm cell: one cell of the "
            "chain after the first (coarse-mesh warm start, then the final mesh), the NLPs built; over all chains. "
            f"Same optimum: manoeuvre time within {100 * SAME_OPTIMUM:.2f} % of the shipped one in every cell.", "",
            "| solver | chain totals [s] | warm cell median / max [s] | largest \\|T - T shipped\\| [%] "
            "| not converged |",
            "|---|---|---:|---:|---|"]
    for solver in SOLVERS:
        s = sums[solver]
        head.append(f"| {solver} | {', '.join(f'{t:.1f}' for t in s['totals'])} | {s['warm_median']:.2f} / "
                    f"{s['warm_max']:.2f} | {100 * s['worst_gap']:.4f} | {', '.join(s['failed']) or '-'} |")
    head += ["", f"Ratios FATROP / IPOPT (same run): best chain {min(new['totals']) / min(base['totals']):.2f}, "
             f"median warm cell {new['warm_median'] / base['warm_median']:.2f}. FATROP finds the same optima: "
             f"{'yes' if same else 'no'}.", "",
             "Where a warm IPOPT cell's CPU time goes (IPOPT's own statistics, over the warm cells of all its "
             f"chains): NLP function evaluations {_share_text(runs['ipopt'])} of the solver's CPU time, the rest "
             "is IPOPT's linear algebra (MUMPS) and bookkeeping; compiling the NLP functions to C can remove at "
             "most that share.", "",
             "| cell | T ipopt [s] | T fatrop [s] | ipopt wall [s] | fatrop wall [s] |", "|---|---:|---:|---:|---:|"]
    for cell in ocp.CHAIN:
        (r_i, w_i), (r_f, w_f) = base["best"][1][cell], new["best"][1][cell]
        head.append(f"| {cell[0]}{cell[1]} | {r_i.manoeuvre_time:.5f} | {r_f.manoeuvre_time:.5f}"
                    f"{'' if r_f.success else ' (' + r_f.status + ')'} | {w_i:.2f} | {w_f:.2f} |")
    head.append("")
    write_atomic(args.out, "\n".join(head) + "\n")
    if not args.cold:
        print(f"wrote {args.out}")
        return
    head += ["## IPOPT chain and cold solves per cell", "",
             "- **chain**: the fastest IPOPT chain above: dry AWD cold, every other cell warm-started from the cell "
             "`ocp.WARM_FROM` names (coarse mesh, then the final mesh; the cells of `ocp.WARM_DIRECT` straight on "
             "the final mesh, marked *). The first cell's time includes the NLP builds.",
             "- **cold**: `ocp.solve_cold` per cell (coarse mesh from the friction guess, then the final mesh), NLPs "
             "already built.", "",
             "| cell | warm from | chain [s] | chain it (final) | cold [s] | cold it (coarse + final) "
             "| T chain [s] | T cold [s] |",
             "|---|---|---|---|---|---|---|---|"]
    rows = []
    cold_total = 0.0
    chain = base["best"][1]
    for cell in ocp.CHAIN:
        result, chain_wall = chain[cell]
        t0 = time.perf_counter()
        coarse = ocp.solve(*cell, mesh=30, degree=2)
        cold = ocp.solve(*cell, warm_start=coarse, **kwargs)
        cold_wall = time.perf_counter() - t0
        cold_total += cold_wall
        parent = ocp.WARM_FROM.get(cell)
        direct = "*" if cell in ocp.WARM_DIRECT else ""
        flags = "".join("" if r.success else f" ({name}: {r.status})" for name, r in (("chain", result),
                                                                                      ("cold", cold)))
        source = f"{parent[0]}{parent[1]}{direct}" if parent else "cold"
        rows.append(f"| {cell[0]}{cell[1]} | {source} | {chain_wall:.1f} "
                    f"| {result.iterations} | {cold_wall:.1f} | {coarse.iterations} + {cold.iterations} | "
                    f"{result.manoeuvre_time:.4f} | {cold.manoeuvre_time:.4f}{flags} |")
        print(rows[-1], flush=True)
    chain_walls = [chain[c][1] for c in ocp.CHAIN]
    tail = ["", f"Total for the 12 cells: chain {base['best'][0]:.1f} s (largest cell {max(chain_walls):.1f} s, "
            f"median {sorted(chain_walls)[len(chain_walls) // 2]:.1f} s), cold {cold_total:.1f} s.",
            "The chain's iteration count is the final mesh's (the coarse solve before it is counted in its time)."]
    write_atomic(args.out, "\n".join(head + rows + tail) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
