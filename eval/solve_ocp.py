"""Solve the minimum-time OCP for one or all 12 cells, save the optima and write results/table4.md.

    python -m eval.solve_ocp --all                 # the 12 cells, warm-started along uturn_env.ocp.WARM_FROM
    python -m eval.solve_ocp --tyre 4 --layout awd  # one cell (solved cold: coarse mesh, then the final mesh)
    python -m eval.solve_ocp --mesh-check           # only the mesh-doubling check of the shipped optima
    python -m eval.solve_ocp --table-only           # only rewrite results/table4.md from the shipped optima
    python -m eval.solve_ocp --env --all            # the env optima (uturn_env.ocp.env_optimum) of the 12 cells

Warm-start tree (``--all``): dry AWD is solved cold (coarse mesh, then the final mesh); every other cell starts from
the solved cell uturn_env.ocp.WARM_FROM names (through the coarse mesh; those in WARM_DIRECT straight on the final
mesh), and falls back on a cold solve if that
fails. One NLP build per mesh serves all cells (the cell's numbers are NLP parameters). Solutions go to
uturn_env/data/optima/ (the shipped optima) unless --out names another folder.

Mesh check (``--all`` and ``--mesh-check``): every optimum is re-solved on the doubled mesh, warm-started from it;
the change of the manoeuvre time must stay below 0.1 %. Written as a section of results/table4.md.

Env optima (``--env``): the env's own optimum of each cell (:func:`uturn_env.ocp.env_optimum.solve_env`, warm-started
from the shipped OCP optimum), replayed in the env; saved to uturn_env/data/env_optima/ (unless --out) and tabulated
in results/env_optimum.md.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from uturn_env import ocp  # noqa: E402
from uturn_env.files import write_atomic  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
LAYOUTS = ("awd", "fwd", "rwd")
MESH_TOLERANCE = 1e-3  # [-] largest relative change of the manoeuvre time when the mesh is doubled
MESH_SECTION = "## Mesh convergence"


def mesh_check(results: dict[tuple[int, str], ocp.OCPResult], verbose: bool = False
               ) -> dict[tuple[int, str], ocp.OCPResult]:
    """Each result re-solved on the doubled mesh (same degree), warm-started from it."""
    fine = {}
    for cell, r in sorted(results.items()):
        fine[cell] = ocp.solve(*cell, mesh=2 * (len(r.mesh) - 1), degree=r.degree, transcription=r.transcription,
                               warm_start=r, verbose=verbose)
        if not fine[cell].success:  # dirt FWD: the adaptive barrier stalls on the doubled mesh; the monotone converges
            fine[cell] = ocp.solve(*cell, mesh=2 * (len(r.mesh) - 1), degree=r.degree, transcription=r.transcription,
                                   warm_start=r, verbose=verbose,
                                   ipopt_options={"mu_strategy": "monotone", "max_iter": 3000})
        change = fine[cell].manoeuvre_time / r.manoeuvre_time - 1
        print(f"mesh check {cell[0]}{cell[1]}: {r.manoeuvre_time:.5f} -> {fine[cell].manoeuvre_time:.5f} s "
              f"({100 * change:+.4f} %, {fine[cell].status}, {fine[cell].wall_time:.1f} s)", flush=True)
    return fine


def _intervals(results: dict[tuple[int, str], ocp.OCPResult]) -> str:
    """The mesh interval counts of the results, as solved (``--mesh N`` is shared among the road segments in
    proportion to their length and rounded per segment, so the count can differ from N)."""
    return ", ".join(map(str, sorted({len(r.mesh) - 1 for r in results.values()})))


def mesh_markdown(results: dict[tuple[int, str], ocp.OCPResult], fine: dict[tuple[int, str], ocp.OCPResult]) -> str:
    """The mesh-doubling section of results/table4.md."""
    passed = [cell for cell in fine if fine[cell].success
              and abs(fine[cell].manoeuvre_time / results[cell].manoeuvre_time - 1) < MESH_TOLERANCE]
    worst = max(abs(fine[c].manoeuvre_time / results[c].manoeuvre_time - 1) for c in fine)
    lines = [MESH_SECTION, "",
             f"Each optimum above (mesh {_intervals(results)} intervals) re-solved on the doubled mesh, same "
             "degree, warm-started from it. Criterion: the manoeuvre time changes by less than "
             f"{100 * MESH_TOLERANCE:.1f} %. Result: {len(passed)} of {len(fine)} cells pass; largest change "
             f"{100 * worst:.4f} %.", "",
             "| tyre | layout | intervals | time [s] | doubled | time doubled [s] | change [%] | status doubled "
             "| < 0.1 % |",
             "|---|---|---|---|---|---|---|---|---|"]
    for cell in sorted(fine):
        r, f = results[cell], fine[cell]
        change = f.manoeuvre_time / r.manoeuvre_time - 1
        lines.append(f"| {cell[0]} | {cell[1]} | {len(r.mesh) - 1} | {r.manoeuvre_time:.5f} | {len(f.mesh) - 1} | "
                     f"{f.manoeuvre_time:.5f} | {100 * change:+.4f} | {f.status} | "
                     f"{'yes' if cell in passed else 'NO'} |")
    return "\n".join(lines) + "\n"


def with_mesh_section(table: str, section: str) -> str:
    """``table`` with its mesh-convergence section replaced by (or extended with) ``section``."""
    head = table.split(MESH_SECTION)[0].rstrip("\n")
    return head + "\n\n" + section


def table4_markdown(results: dict[tuple[int, str], ocp.OCPResult]) -> str:
    """The comparison with the paper's Table 4 as markdown; the transcription, degree and mesh are the results'."""
    schemes = ", ".join(sorted({r.transcription.capitalize() for r in results.values()}))
    degrees = ", ".join(map(str, sorted({r.degree for r in results.values()})))
    lines = [
        "# Table 4 reproduction: minimum-time U-turn",
        "",
        f"Direct collocation ({schemes}, degree {degrees}, mesh {_intervals(results)} intervals), CasADi + IPOPT, "
        "default driver limits "
        "(uturn_env.params.DriverLimits). Generated by `python -m eval.solve_ocp --all`.",
        "",
        "| tyre | layout | status | time [s] | paper [s] | diff [%] | exit [km/h] | paper [km/h] | diff [km/h] "
        "| iterations | solve [s] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (tyre, layout), r in sorted(results.items()):
        paper_t, paper_v = ocp.PAPER_TABLE4[(tyre, layout)]
        lines.append(
            f"| {tyre} | {layout} | {r.status} | {r.manoeuvre_time:.3f} | {paper_t:.3f} | "
            f"{100 * (r.manoeuvre_time / paper_t - 1):+.2f} | {3.6 * r.exit_speed:.1f} | {paper_v:.0f} | "
            f"{3.6 * r.exit_speed - paper_v:+.1f} | {r.iterations} | {r.wall_time:.1f} |")
    lines += ["", "Layout order per surface (the paper: AWD < FWD < RWD):", ""]
    for tyre in (1, 2, 3, 4):
        cells = [results.get((tyre, lay)) for lay in LAYOUTS]
        if all(c is not None for c in cells):
            times = [c.manoeuvre_time for c in cells]  # type: ignore[union-attr]
            ok = times[0] < times[1] < times[2]
            lines.append(f"- tyre {tyre}: AWD {times[0]:.3f} < FWD {times[1]:.3f} < RWD {times[2]:.3f}: "
                         f"{'yes' if ok else 'NO'}")
    return "\n".join(lines) + "\n"


def env_markdown(results: dict[tuple[int, str], ocp.EnvOptimum]) -> str:
    """results/env_optimum.md: the env optimum of each cell against its OCP optimum."""
    lines = [
        "# The env's own optimum per cell",
        "",
        "Generated by `python -m eval.solve_ocp --env --all` (`uturn_env.ocp.env_optimum.solve_env`): env actions "
        "optimised through the env's own control step (0.05 s, 5 RK4 substeps, power cap, road edges checked at "
        f"the step ends, {1000 * ocp.ROAD_MARGIN:.0f} mm margin, Table 3 exit conditions), warm-started from the "
        "shipped OCP optimum; the time is the replay's in `gym.make(\"uturn_env:UTurn-v0\")`.",
        "",
        "| cell | OCP [s] | env optimum, replayed [s] | gap [%] | steps | NLP - replay [s] | edge distance [m] "
        "| exit [km/h] | IPOPT it | status | wall [s] |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|",
    ]
    for (tyre, layout), r in results.items():
        gap = 100 * (r.manoeuvre_time / r.ocp_time - 1)
        lines.append(f"| {tyre}-{layout} | {r.ocp_time:.4f} | {r.manoeuvre_time:.4f} | {gap:+.3f} | "
                     f"{len(r.actions)} | {r.nlp_time - r.manoeuvre_time:+.1e} | {r.edge_distance:.4f} | "
                     f"{3.6 * r.exit_speed:.1f} | {r.iterations} | {r.status} | {r.wall_time:.0f} |")
    return "\n".join(lines) + "\n"


def solve_env_cells(cells: list[tuple[int, str]], out: Path, verbose: bool = False
                    ) -> dict[tuple[int, str], ocp.EnvOptimum]:
    results = {}
    for cell in cells:
        r = ocp.solve_env(*cell, verbose=verbose)
        path = r.save(out / f"tyre{cell[0]}_{cell[1]}.npz")
        print(f"tyre {cell[0]} {cell[1]}: {r.status}, {r.iterations} it, {r.wall_time:.0f} s: env optimum "
              f"{r.manoeuvre_time:.4f} s ({100 * (r.manoeuvre_time / r.ocp_time - 1):+.3f} % vs OCP "
              f"{r.ocp_time:.4f}), {len(r.actions)} steps, edge {r.edge_distance:.4f} m -> {path}", flush=True)
        results[cell] = r
    return results


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tyre", type=int, choices=(1, 2, 3, 4), help="surface (Table 1)")
    parser.add_argument("--layout", choices=LAYOUTS, help="drivetrain")
    parser.add_argument("--all", action="store_true", help="all 12 cells along the warm-start tree")
    parser.add_argument("--mesh-check", action="store_true",
                        help="only re-solve the shipped optima on the doubled mesh and update the table's section")
    parser.add_argument("--no-mesh-check", action="store_true", help="with --all: skip the doubled-mesh check")
    parser.add_argument("--mesh", type=int, default=60, help="number of mesh intervals")
    parser.add_argument("--degree", type=int, default=3, help="collocation degree")
    parser.add_argument("--out", type=Path, default=None, help="folder for the .npz files (default: shipped optima)")
    parser.add_argument("--table", type=Path, default=ROOT / "results" / "table4.md", help="markdown table to write")
    parser.add_argument("--verbose", action="store_true", help="print IPOPT's iterations")
    parser.add_argument("--env", action="store_true", help="solve the env optima (from the shipped OCP optima)")
    parser.add_argument("--table-only", action="store_true",
                        help="only rewrite the table from the saved optima in --out, solving nothing: --table from "
                        "the OCP optima (keeping its mesh-convergence section), with --env results/env_optimum.md "
                        "from the env optima")
    args = parser.parse_args(argv)
    if args.table_only and not args.env:
        if args.all or args.mesh_check or args.tyre is not None or args.layout is not None:
            parser.error("--table-only goes alone (or with --env, --out, --table)")
        folder = args.out or ocp.optimum_path(1, "awd").parent
        saved = {cell: ocp.load(folder / f"tyre{cell[0]}_{cell[1]}.npz") for cell in ocp.CHAIN}
        table = table4_markdown(saved)
        old = args.table.read_text() if args.table.is_file() else ""
        if MESH_SECTION in old:
            table = with_mesh_section(table, old[old.index(MESH_SECTION):])
        write_atomic(args.table, table)
        print(f"wrote {args.table}")
        return
    if args.table_only:
        folder = args.out or ocp.env_optimum_path(1, "awd").parent
        loaded = {cell: ocp.load_env(folder / f"tyre{cell[0]}_{cell[1]}.npz") for cell in ocp.CHAIN}
        target = ROOT / "results" / "env_optimum.md"
        write_atomic(target, env_markdown(loaded))
        print(f"wrote {target}")
        return
    if args.env:
        if args.all == (args.tyre is not None or args.layout is not None):
            parser.error("--env: give either --all or both --tyre and --layout")
        cells = list(ocp.CHAIN) if args.all else [(args.tyre, args.layout)]
        out = args.out or ocp.env_optimum_path(1, "awd").parent
        env_results = solve_env_cells(cells, out, args.verbose)
        if args.all:
            target = ROOT / "results" / "env_optimum.md"
            write_atomic(target, env_markdown(env_results))
            print(f"wrote {target}")
        failed = [cell for cell, r in env_results.items() if not r.success]
        if failed:
            raise SystemExit(f"not converged or not finished: {failed}")
        return
    if args.mesh_check:
        if args.all or args.tyre is not None or args.layout is not None:
            parser.error("--mesh-check goes alone")
        shipped = {cell: ocp.load_optimum(*cell) for cell in ocp.CHAIN}
        fine = mesh_check(shipped, args.verbose)
        old = args.table.read_text() if args.table.is_file() else table4_markdown(shipped)
        write_atomic(args.table, with_mesh_section(old, mesh_markdown(shipped, fine)))
        print(f"wrote {args.table}")
        return
    if args.all == (args.tyre is not None or args.layout is not None):
        parser.error("give either --all or both --tyre and --layout")
    if not args.all and (args.tyre is None or args.layout is None):
        parser.error("--tyre and --layout go together")
    out = args.out or ocp.optimum_path(1, "awd").parent
    kwargs = {"mesh": args.mesh, "degree": args.degree, "verbose": args.verbose}

    def report(r: ocp.OCPResult) -> None:
        path = r.save(out / f"tyre{r.tyre}_{r.layout}.npz")
        paper_t, paper_v = ocp.PAPER_TABLE4[(int(r.tyre), r.layout)]
        print(f"tyre {r.tyre} {r.layout}: {r.status}, {r.iterations} it, {r.wall_time:.1f} s: "
              f"T = {r.manoeuvre_time:.3f} s ({100 * (r.manoeuvre_time / paper_t - 1):+.2f} % vs {paper_t}), "
              f"exit {3.6 * r.exit_speed:.1f} km/h (paper {paper_v:.0f}) -> {path}", flush=True)

    if args.all:
        results = ocp.solve_all(on_result=report, **kwargs)
        table = table4_markdown(results)
        if not args.no_mesh_check:
            table = with_mesh_section(table, mesh_markdown(results, mesh_check(results, args.verbose)))
        write_atomic(args.table, table)
        print(f"wrote {args.table}")
        failed = [cell for cell, r in results.items() if not r.success]
        if failed:
            raise SystemExit(f"not converged: {failed}")
    else:
        result = ocp.solve_cold(args.tyre, args.layout, **kwargs)
        report(result)
        if not result.success:
            raise SystemExit(f"not converged: {result.status}")


if __name__ == "__main__":
    main()
