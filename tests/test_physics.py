"""The equations against known answers: Table 1 curves, static loads, closed-form coast-down, linear bicycle
model, mirror symmetry, backend agreement, and robustness of the guards."""

import math

import casadi as ca
import numpy as np
import pytest

from uturn_env import TYRES, Layout, Road, Tyre, UTurnEnv, Vehicle, derivatives, make_model, trim_state
from uturn_env.backend import MATH, NUMPY, CasadiOps
from uturn_env.dynamics import ALPHA, BETA, N_STATES, OMEGA, SN, V
from uturn_env.params import get_layout, get_tyre
from uturn_env.road import U_TURN
from uturn_env.simulate import N_SIM, Integrator
from uturn_env.tyre import magic_formula

STRAIGHT = Road(segments=((5000.0, 0.0),), left_width=50.0, right_width=50.0, name="straight")


@pytest.mark.parametrize("number,stiffness", [(1, 10), (2, 10), (3, 10), (4, 1)])
def test_tyre_stiffness(number, stiffness):
    tyre = TYRES[number]
    assert tyre.stiffness == pytest.approx(stiffness, rel=2e-4)
    # the slope of the curve at zero slip is B C D
    eps = 1e-7
    assert magic_formula(eps, tyre) / eps == pytest.approx(stiffness, rel=1e-4)


@pytest.mark.parametrize("number", [1, 2])
def test_asphalt_peaks_at_D(number):
    tyre = TYRES[number]
    sigma = np.linspace(0, 1.5, 150001)
    mu = magic_formula(sigma, tyre)
    assert mu.max() == pytest.approx(tyre.D, abs=1e-6)
    if number == 1:  # MODEL.md: tyre 1 peaks at sigma ~ 0.15
        assert sigma[mu.argmax()] == pytest.approx(0.15, abs=0.01)


@pytest.mark.parametrize("number", [3, 4])
def test_offroad_curves_monotonic_towards_D(number):
    tyre = TYRES[number]
    sigma = np.linspace(0, 1.0, 10001)
    mu = magic_formula(sigma, tyre)
    assert np.all(np.diff(mu) > 0)
    assert mu[-1] < tyre.D and mu[-1] > 0.8 * tyre.D


def test_static_loads_61_39():
    veh = Vehicle()
    assert veh.static_load_front == pytest.approx(0.61, abs=0.005)
    assert veh.static_load_rear == pytest.approx(0.39, abs=0.005)
    # the trim state is an equilibrium of the loads and the forces (only V, ss move: drag)
    model = make_model(1, "awd")
    x = trim_state(15.0, model)
    dx = derivatives(x, (0.0, 0.0), model, 0.0)
    assert all(abs(dx[i]) < 1e-12 for i in range(1, 11))


def run_env(env, actions):
    env.reset()
    states = []
    for a in actions:
        _, _, terminated, _, info = env.step(np.asarray(a))
        states.append(info["state"])
        if terminated:
            break
    return np.array(states)


def test_coast_down_closed_form():
    """V(t) = V0 / (1 + KD V0 t / M_eff) with M_eff = M + 2 IM / r^2 (the spinning axles' inertia); with the
    axle inertia made small the paper's V0 / (1 + KD V0 t / M) holds."""
    veh = Vehicle()
    for vehicle, substeps in ((veh, 5), (Vehicle(axle_inertia=0.05), 40)):
        env = UTurnEnv(1, "awd", vehicle=vehicle, road=STRAIGHT, substeps=substeps, progress_weight=0)
        env.reset(options={"speed": 30.0})
        states = run_env_from_here(env, 200)
        t = 0.05 * np.arange(1, 201)
        m_eff = vehicle.mass + 2 * vehicle.axle_inertia / vehicle.wheel_radius**2
        closed = 30.0 / (1 + vehicle.drag * 30.0 * t / m_eff)
        np.testing.assert_allclose(states[:, V], closed, rtol=2e-5)
        paper = 30.0 / (1 + vehicle.drag * 30.0 * t / vehicle.mass)
        tol = 1e-4 if vehicle.axle_inertia < 0.1 else 2e-3  # 0.1 % vs 3.5 % extra inertia
        np.testing.assert_allclose(states[:, V], paper, rtol=tol)


def run_env_from_here(env, n, action=(0.0, 0.0)):
    out = []
    for _ in range(n):
        _, _, _, _, info = env.step(np.asarray(action))
        out.append(info["state"])
    return np.array(out)


@pytest.mark.parametrize("tyre", [1, 3])
def test_steady_cornering_matches_linear_bicycle(tyre):
    """Small-slip steady state: Omega = V delta / L (equal normalised axle stiffness -> neutral steer) and
    beta = Omega b / V - V Omega / (g B C D) (rear axle slip carrying its share of the lateral force)."""
    vehicle = Vehicle(drag=0.0)
    env = UTurnEnv(tyre, "rwd", vehicle=vehicle, road=STRAIGHT, progress_weight=0)
    env.reset(options={"speed": 15.0})
    steer = 0.005  # lateral acceleration 0.045 g: inside the linear range of every tyre
    run_env_from_here(env, 1, (steer / 0.05, 0.0))  # one step of steer rate 0.4 rad/s -> delta = 0.005 rad
    states = run_env_from_here(env, 100)
    x = states[-1]
    assert env.sim_state[14] == pytest.approx(steer)
    speed, L, g = x[V], vehicle.wheelbase, vehicle.g
    yaw_rate = speed * steer / L
    assert x[OMEGA] == pytest.approx(yaw_rate, rel=0.01)
    drift = yaw_rate * vehicle.cg_to_rear / speed - speed * yaw_rate / (g * TYRES[tyre].stiffness)
    assert x[BETA] == pytest.approx(drift, rel=0.02)


def test_mirror_symmetry_on_straight_road():
    rng = np.random.default_rng(3)
    actions = np.column_stack([rng.uniform(-1, 1, 80), rng.uniform(-0.3, 1, 80)])
    env = UTurnEnv(2, "rwd", road=STRAIGHT, progress_weight=0)
    left = run_env(env, actions)
    right = run_env(env, actions * [-1, 1])
    for i in (BETA, OMEGA, SN, ALPHA):
        np.testing.assert_allclose(right[:, i], -left[:, i], atol=1e-12, rtol=0)
    for i in (V, 3, 4, 7, 8, 9, 10, 11):
        np.testing.assert_allclose(right[:, i], left[:, i], atol=1e-12, rtol=0)
    assert np.abs(left[:, BETA]).max() > 0.01  # the sequence really steers


def random_states(n, rng):
    """Broad, adversarial states: standstill to 60 m/s, any drift, locked and spinning wheels, backwards."""
    z = np.empty((n, N_SIM))
    z[:, 0] = np.where(rng.random(n) < 0.3, rng.uniform(0, 1.5, n), rng.uniform(0, 60, n))
    z[:, 1] = rng.uniform(-math.pi, math.pi, n)
    z[:, 2] = rng.uniform(-4, 4, n)
    spin = lambda: np.where(rng.random(n) < 0.3, 0.0, rng.uniform(-20, 300, n))  # noqa: E731
    z[:, 3], z[:, 4] = spin(), spin()
    z[:, 5:9] = rng.uniform(-1.2, 1.2, (n, 4))
    z[:, 9:11] = rng.uniform(0, 1, (n, 2))
    z[:, 11] = rng.uniform(-10, 100, n)
    z[:, 12] = rng.uniform(-9, 9, n)
    z[:, 13] = rng.uniform(-math.pi, math.pi, n)
    z[:, 14] = rng.uniform(-0.52, 0.52, n)
    z[:, 15] = rng.uniform(-1, 1, n)
    return z


@pytest.mark.parametrize("tyre,layout", [(1, "rwd"), (4, "awd"), (2, "fwd")])
def test_no_nan_from_adversarial_states(tyre, layout):
    """10^5 integrator steps from adversarial states with extreme rates stay finite."""
    model = make_model(tyre, layout)
    integ = Integrator(model, U_TURN, 0.05, 5)
    rng = np.random.default_rng(tyre)
    z = random_states(20000, rng)
    for _ in range(5):
        rates = np.column_stack([rng.choice([-1.0, 1.0], len(z)), rng.choice([-1.0, 1.0], len(z))])
        z = integ.step(np.ascontiguousarray(z), rates)
        assert np.isfinite(z).all()


def test_no_nan_in_adversarial_episodes():
    """Full throttle from low speed, locked brakes, full lock at speed, random flailing: 10^5 env steps."""
    from uturn_env.vector import UTurnVectorEnv

    rng = np.random.default_rng(0)
    for options, policy in [
        ({"speed": 2.5}, lambda n: np.column_stack([rng.uniform(-1, 1, n), np.ones(n)])),
        ({"speed": 30.0}, lambda n: np.column_stack([np.zeros(n), -np.ones(n)])),
        ({"speed": 30.0}, lambda n: np.column_stack([np.ones(n), np.ones(n)])),
        ({"speed_noise": 1.0}, lambda n: rng.choice([-1.0, 1.0], (n, 2))),
    ]:
        venv = UTurnVectorEnv(num_envs=250, tyre=int(rng.integers(1, 5)), layout=str(rng.choice(["fwd", "rwd", "awd"])))
        obs, _ = venv.reset(seed=1, options=options)
        for _ in range(100):
            obs, reward, term, trunc, info = venv.step(policy(250))
            assert np.isfinite(obs).all() and np.isfinite(reward).all()
            assert np.isfinite(info["state"]).all()
            assert not np.any(info["termination"] == 6)


def test_backends_agree():
    """numpy scalars, numpy batches, CasADi symbols and the generated C code evaluate the same equations."""
    rng = np.random.default_rng(7)
    model = make_model(3, "awd")
    z = random_states(50, rng)
    z[:, 0] = rng.uniform(5, 30, 50)  # normal range
    for row in z[:5]:
        x, u = list(row[:N_STATES]), (row[14], row[15])
        ref = np.array(derivatives(x, u, model, 0.1, NUMPY), dtype=float)
        scalar = np.array(derivatives(x, u, model, 0.1, MATH))
        xs, us = ca.SX.sym("x", N_STATES), ca.SX.sym("u", 2)
        f = ca.Function("f", [xs, us], [ca.vertcat(*derivatives([xs[i] for i in range(14)], [us[0], us[1]], model,
                                                                0.1, CasadiOps()))])
        sym = np.array(f(x, u)).ravel()
        np.testing.assert_allclose(scalar, ref, rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(sym, ref, rtol=1e-12, atol=1e-10)
    batch = np.array(derivatives(list(z[:, :N_STATES].T), (z[:, 14], z[:, 15]), model, 0.1, NUMPY))
    for k in range(0, 50, 7):
        one = derivatives(list(z[k, :N_STATES]), (z[k, 14], z[k, 15]), model, 0.1, MATH)
        np.testing.assert_allclose(batch[:, k], one, rtol=1e-13, atol=1e-12)
    rates = rng.uniform(-1, 1, (50, 2))
    c_int, np_int = Integrator(model, U_TURN, 0.05, 5, "c"), Integrator(model, U_TURN, 0.05, 5, "numpy")
    np.testing.assert_allclose(c_int.step(z, rates), np_int.step(z, rates), rtol=1e-10, atol=1e-10)
    # the whole control step (rates, RK4, power cap, observation, termination, finish fraction)
    outs = []
    for integ in (c_int, np_int):
        arrays = (np.empty_like(z), np.empty((50, 27)), np.empty(50), np.empty(50))
        integ.control(z, rates, *arrays)
        outs.append(arrays)
    for c_arr, np_arr in zip(*outs):
        np.testing.assert_allclose(c_arr, np_arr, rtol=1e-10, atol=1e-10)
    assert len(set(outs[0][2])) > 1  # the random states end in several different ways
    np.testing.assert_allclose(c_int.observe(z), np_int.observe(z), rtol=1e-10, atol=1e-10)


def test_guards_inactive_in_normal_range():
    """In the normal range the algebraic slips equal the paper's practical slips (eqs. 10-14) exactly."""
    from uturn_env.dynamics import wheel_velocities
    from uturn_env.params import GUARDS
    from uturn_env.tyre import practical_slips, theoretical_slips

    model = make_model(1, "awd")
    x = [20.0, 0.1, 0.5, 75.0, 72.0] + [0.0] * 9
    vxr, vyr, vxf, vyf = wheel_velocities(x, 0.05, model, NUMPY)
    for vx, vy, w in ((vxr, vyr, x[3] * 0.28), (vxf, vyf, x[4] * 0.28)):
        kappa, lam = practical_slips(vx, vy, w)
        sx, sy = theoretical_slips(vx, vy, w, GUARDS)
        assert sx == pytest.approx(kappa / (1 + kappa), rel=1e-13)
        assert sy == pytest.approx(math.tan(lam) / (1 + kappa), rel=1e-13)


@pytest.mark.parametrize("bad,match", [(5, "unknown tyre 5"), ("dry", "unknown tyre 'dry'"), (True, "unknown tyre")])
def test_bad_tyre(bad, match):
    with pytest.raises(ValueError, match=match):
        get_tyre(bad)


def test_bad_layout_and_custom_presets():
    with pytest.raises(ValueError, match="unknown layout 'xwd'.*'fwd', 'rwd', 'awd'"):
        get_layout("xwd")
    with pytest.raises(ValueError, match="drive_split must be in"):
        Layout("odd", 1.5)
    with pytest.raises(ValueError, match="Tyre.D must be > 0"):
        Tyre(B=1, C=1, D=-1, E=0)
    with pytest.raises(ValueError, match="Vehicle.mass must be > 0"):
        Vehicle(mass=-5)
    model = make_model(Tyre(B=10, C=1.5, D=0.8, E=0), Layout("mostly-rear", 0.7))
    assert model.tyre.stiffness == pytest.approx(12) and model.layout.drive_split == 0.7


def test_road_geometry():
    assert U_TURN.length == pytest.approx(10 * math.pi + 60)
    assert U_TURN.breakpoints == pytest.approx((30.0, 30 + 10 * math.pi))
    x, y, psi = U_TURN.centre_line(np.array([U_TURN.length]))
    assert (x[0], y[0], psi[0]) == pytest.approx((0.0, 20.0, math.pi), abs=1e-9)
    assert U_TURN.curvature(np.array([10.0, 40.0, 80.0])) == pytest.approx([0.0, 0.1, 0.0])
    with pytest.raises(ValueError, match="length must be > 0"):
        Road(segments=((-1.0, 0.0),))
    with pytest.raises(ValueError, match="must exceed the road half-width"):
        Road(segments=((10.0, 0.5),))
