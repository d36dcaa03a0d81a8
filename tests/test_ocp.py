"""The minimum-time OCP (uturn_env.ocp) against the paper's Table 4, mesh refinement, files and the env replay."""

from __future__ import annotations

import numpy as np
import pytest

from uturn_env import ocp
from uturn_env.dynamics import SN, STATE_NAMES, V
from uturn_env.env import UTurnEnv

LAYOUTS = ("awd", "fwd", "rwd")
#: Measured: tyre 4 AWD, 30 intervals, Radau degree 2, cold start (Solve_Succeeded in ~40 iterations).
COARSE_TIME = 7.73112  # [s]


@pytest.fixture(scope="module")
def coarse() -> ocp.OCPResult:
    return ocp.solve(4, "awd", mesh=30, degree=2)


def test_coarse_solve_matches_measurement_and_paper(coarse: ocp.OCPResult) -> None:
    assert coarse.success, coarse.status
    assert coarse.manoeuvre_time == pytest.approx(COARSE_TIME, rel=2e-4)
    paper_time, paper_exit = ocp.PAPER_TABLE4[(4, "awd")]
    assert coarse.manoeuvre_time == pytest.approx(paper_time, rel=0.025)
    assert 3.6 * coarse.exit_speed == pytest.approx(paper_exit, abs=3.0)
    # Table 3 at the finish, and the path constraints on the solution points
    assert abs(coarse.state("beta")[-1]) < 1e-6 and abs(coarse.state("Omega")[-1]) < 1e-6
    assert np.all(np.abs(coarse.steer) <= coarse.limits.max_steer + 1e-9)
    assert np.all(np.abs(coarse.state("sn")) <= 5.0 + 1e-6)
    assert np.all(np.diff(coarse.t) > 0) and np.all(np.diff(coarse.ss) > 0)


def test_parametric_equations_equal_the_numeric_ones() -> None:
    """The NLP's stand-in model (cell numbers as symbols) evaluates uturn_env.dynamics to the same numbers."""
    import casadi as ca

    from uturn_env.backend import CasadiOps
    from uturn_env.dynamics import derivatives
    from uturn_env.params import GUARDS, Vehicle, make_model

    model = make_model(3, "fwd", Vehicle(mass=1400.0, cg_height=0.55))
    p = ca.SX.sym("p", len(ocp.PARAMETER_NAMES))
    x = ca.SX.sym("x", 14)
    stand_in = ocp._symbolic_model(p, model.limits, GUARDS)
    f = ca.Function("f", [x, p], [ca.vertcat(*derivatives([x[i] for i in range(14)], (0.1, 0.2), stand_in, 0.1,
                                                            CasadiOps()))])
    state = [15.0, 0.1, 0.5, 55.0, 56.0, 0.2, 0.3, 0.05, 0.1, 0.4, 0.6, 10.0, 0.5, 0.05]
    numeric = derivatives(state, (0.1, 0.2), model, 0.1)
    np.testing.assert_allclose(np.asarray(f(state, ocp.parameter_values(model))).ravel(), numeric, rtol=1e-12)


def test_solver_reproduces_the_shipped_optima_cold_and_warm() -> None:
    """CI checks the solver itself, not only the shipped files: gravel AWD cold (coarse mesh from the friction
    guess, then the final mesh) and gravel RWD warm-started from it, as ``solve_all`` chains them, land on the
    shipped optima (written by ``python -m eval.solve_ocp --all``) within 0.05 %."""
    results = ocp.solve_all([(4, "awd"), (4, "rwd")])
    assert ocp.WARM_FROM[(4, "rwd")] == (4, "awd")  # so the second cell is the warm one
    for cell, result in results.items():
        shipped = ocp.load_optimum(*cell)
        assert result.success, (cell, result.status)
        assert result.manoeuvre_time == pytest.approx(shipped.manoeuvre_time, rel=5e-4), cell
        assert result.exit_speed == pytest.approx(shipped.exit_speed, rel=5e-3), cell
        # the same path, not only the same time: the lateral offset along the road within 5 cm
        assert np.max(np.abs(result.state("sn") - np.interp(result.ss, shipped.ss, shipped.state("sn")))) < 0.05
        # the benchmark's time split: function evaluations are part of the solver's own CPU time (both steps)
        assert 0 < result.function_cpu_time < result.solver_cpu_time <= result.wall_time + 1e-3, cell
    assert np.isnan(ocp.load_optimum(4, "awd").solver_cpu_time)  # not saved with a result


def test_ipopt_options_reach_both_steps_of_a_warm_solve() -> None:
    """The caller's IPOPT options hold for the coarse and the final mesh of ``solve_warm``: with no iteration
    allowed, neither step can converge, so the result is not a success (before, the final mesh ran on the defaults
    and converged, so options given to ``solve_warm`` or ``solve_all`` silently changed only the coarse step)."""
    result = ocp.solve_warm(4, "rwd", ocp.load_optimum(4, "awd"), ipopt_options={"max_iter": 0})
    assert not result.success and result.iterations == 0, (result.status, result.iterations)


def test_one_build_serves_every_cell(coarse: ocp.OCPResult) -> None:
    builds = ocp.cache_info()
    # same structure as the fixture: no new build (gravel RWD: ~40 iterations; wet RWD cold needs ~860)
    other = ocp.solve(4, "rwd", mesh=30, degree=2)
    assert ocp.cache_info() == builds
    assert other.success, other.status
    assert abs(other.manoeuvre_time - coarse.manoeuvre_time) > 0.1  # a different cell, not the fixture's numbers
    assert other.manoeuvre_time == pytest.approx(ocp.PAPER_TABLE4[(4, "rwd")][0], rel=0.03)


def test_results_table4_is_the_shipped_optima_table(tmp_path) -> None:
    """results/table4.md is what ``--table-only`` writes from the shipped optima: the mesh it names (the
    intervals as solved, 61 for ``--mesh 60``), the statuses, times and iterations are the files'."""
    from pathlib import Path

    from eval import solve_ocp

    shipped = Path(solve_ocp.ROOT) / "results" / "table4.md"
    copy = tmp_path / "table4.md"
    copy.write_text(shipped.read_text())
    solve_ocp.main(["--table-only", "--table", str(copy)])
    assert copy.read_text() == shipped.read_text()
    (intervals,) = {len(ocp.load_optimum(*cell).mesh) - 1 for cell in ocp.CHAIN}
    assert f"degree 3, mesh {intervals} intervals)" in shipped.read_text()


def test_shipped_optima_reproduce_table4() -> None:
    for tyre in (1, 2, 3, 4):
        times = []
        for layout in LAYOUTS:
            result = ocp.load_optimum(tyre, layout)
            paper_time, paper_exit = ocp.PAPER_TABLE4[(tyre, layout)]
            assert result.success, (tyre, layout, result.status)
            # MODEL.md §9: a direct solution lands within ~2.5 % of Table 4 and slightly faster; 11 cells are
            # within 2 %, gravel FWD is 2.3 % faster (see results/table4.md)
            assert -0.025 < result.manoeuvre_time / paper_time - 1 < 0.0, (tyre, layout, result.manoeuvre_time)
            assert abs(3.6 * result.exit_speed - paper_exit) < 3.0, (tyre, layout, result.exit_speed)
            times.append(result.manoeuvre_time)
        assert times[0] < times[1] < times[2], (tyre, times)  # AWD < FWD < RWD


def test_save_load_round_trip(coarse: ocp.OCPResult, tmp_path) -> None:
    path = coarse.save(tmp_path / "cell.npz")
    again = ocp.load(path)
    for name in ("ss", "t", "states", "steer", "torque", "mesh", "steer_rate", "torque_rate"):
        np.testing.assert_array_equal(getattr(again, name), getattr(coarse, name))
    for name in ("tyre", "layout", "manoeuvre_time", "exit_speed", "status", "success", "iterations", "limits"):
        assert getattr(again, name) == getattr(coarse, name)
    assert [p.name for p in tmp_path.iterdir()] == ["cell.npz"]  # the atomic write left no temporary file


def test_corrupt_or_foreign_file_is_a_clear_error(tmp_path) -> None:
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="not a readable OCP result"):
        ocp.load(bad)
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, x=np.zeros(3))
    with pytest.raises(ValueError, match="missing"):
        ocp.load(foreign)
    with pytest.raises(FileNotFoundError):
        ocp.load(tmp_path / "absent.npz")


def test_bad_arguments_name_the_value() -> None:
    with pytest.raises(ValueError, match="unknown tyre 7"):
        ocp.solve(7, "awd")
    with pytest.raises(ValueError, match="mesh"):
        ocp.solve(1, "awd", mesh=-1.0)
    with pytest.raises(ValueError, match="transcription"):
        ocp.solve(1, "awd", transcription="trapezoid")
    with pytest.raises(ValueError, match="layout"):
        ocp.load_optimum(1, "4wd")


def test_at_time_interpolates_the_solution(coarse: ocp.OCPResult) -> None:
    mid = 0.5 * (coarse.t[10] + coarse.t[11])
    values = coarse.at_time([coarse.t[10], mid])
    assert values["V"][0] == pytest.approx(coarse.states[10, V])
    assert min(coarse.states[10:12, SN]) - 1e-12 <= values["sn"][1] <= max(coarse.states[10:12, SN]) + 1e-12
    assert set(STATE_NAMES) <= set(values)


def test_replay_follows_the_optimum_open_loop() -> None:
    """Gravel FWD replayed open-loop in the env; measured: first 2 s errors V 0.005 m/s, sn 0.001 m, finish +0.002 s."""
    result = ocp.load_optimum(4, "fwd")
    env = UTurnEnv(4, "fwd", progress_weight=0.0)
    driver = ocp.ReplayDriver(result, control_period=env.control_period)
    obs, info = env.reset()
    driver.reset()
    errors = []
    for _ in range(400):
        obs, _, terminated, truncated, info = env.step(driver(obs))
        ref = result.at_time(info["t"])
        if info["t"] <= 2.0:
            errors.append((abs(info["state"][V] - ref["V"]), abs(info["state"][SN] - ref["sn"])))
        if terminated or truncated:
            break
    errors = np.array(errors)
    assert errors[:, 0].max() < 0.05 and errors[:, 1].max() < 0.05
    assert info["termination"] == "finished"
    assert info["manoeuvre_time"] == pytest.approx(result.manoeuvre_time, abs=0.02)


@pytest.mark.slow
def test_mesh_doubling_changes_the_time_by_less_than_0_1_percent() -> None:
    for cell in ocp.CHAIN:
        shipped = ocp.load_optimum(*cell)
        fine = ocp.solve(*cell, mesh=2 * (len(shipped.mesh) - 1), degree=shipped.degree, warm_start=shipped)
        if not fine.success:  # as eval.solve_ocp --mesh-check: dirt FWD converges with the monotone barrier
            fine = ocp.solve(*cell, mesh=2 * (len(shipped.mesh) - 1), degree=shipped.degree, warm_start=shipped,
                             ipopt_options={"mu_strategy": "monotone", "max_iter": 3000})
        assert fine.success, (cell, fine.status)
        assert abs(fine.manoeuvre_time / shipped.manoeuvre_time - 1) < 1e-3, (cell, fine.manoeuvre_time)


@pytest.mark.slow
def test_all_cells_converge_cold_and_warm() -> None:
    results = ocp.solve_all()
    for cell, result in results.items():
        assert result.success, (cell, result.status)
        assert result.manoeuvre_time == pytest.approx(ocp.load_optimum(*cell).manoeuvre_time, rel=1e-3)
        cold = ocp.solve_cold(*cell)
        assert cold.success, (cell, cold.status)
        # the problem is nonconvex: a cold start may end in a worse local optimum (dry RWD: 6.472 s against the
        # chain's 6.438 s, results/bench_ocp.md), but it never beats the shipped optimum
        assert cold.manoeuvre_time >= result.manoeuvre_time * (1 - 1e-3), (cell, cold.manoeuvre_time)
