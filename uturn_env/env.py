"""UTurnEnv: the minimum-time U-turn as a Gymnasium environment (one car)."""

from __future__ import annotations

import math
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import episode
from .backend import MATH
from .dynamics import ALPHA, BETA, N_STATES, OMEGA, SN, SS, V, trim_state
from .params import DRIVER_LIMITS, DriverLimits, LayoutLike, Model, TyreLike, Vehicle, make_model
from .road import U_TURN, Road
from .simulate import DEFAULT_TRIG, N_SIM, STEER, TORQUE, Integrator

START_SPEED = 55.0 / 3.6  # [m/s] Table 3
#: The randomised starts used for robustness work and the leaderboard: uniform +- these around Table 3.
MAX_EPISODE_STEPS = 400  # truncation of the registered id: 20 s at the default control period of 0.05 s
RANDOM_START = {"speed_noise": 1.0, "offset_noise": 0.5, "heading_noise": 0.05}
_RESET_KEYS = {"speed", "offset", "heading", "distance", "speed_noise", "offset_noise", "heading_noise",
               "distance_noise"}


def resolve_limits(limits: DriverLimits | None, **overrides: float | None) -> DriverLimits:
    """Driver limits from a :class:`DriverLimits` and/or individual keyword overrides (None = keep)."""
    base = limits if limits is not None else DRIVER_LIMITS
    if not isinstance(base, DriverLimits):
        raise ValueError(f"limits must be a uturn_env.DriverLimits, got {limits!r}")
    changes = {k: v for k, v in overrides.items() if v is not None}
    for key, value in changes.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{key} must be a number, got {value!r}")
    return DriverLimits(**{**base.__dict__, **changes}) if changes else base


def check_positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


class UTurnEnv(gym.Env[np.ndarray, np.ndarray]):
    r"""Drive a car through a 180 deg U-turn in minimum time (Tavernini et al., 2013).

    ## Description
    A 14-state vehicle model (MODEL.md §3): planar car body, Pacejka combined-slip tyres with relaxation, load
    transfer with suspension lag, spinning wheels with a 110 kW power limit and a front/rear/all-wheel-drive torque
    split. The road (MODEL.md §7) is a 30 m straight, a 180 deg left arc of 10 m radius and a 30 m straight, 10 m
    wide. The episode starts at 55 km/h and ends when the car crosses the finish line 91.416 m down the road.
    Four road surfaces (``tyre`` 1 dry, 2 wet, 3 dirt, 4 gravel) and three layouts (``layout`` fwd, rwd, awd).

    ## Action Space
    ``Box(-1, 1, (2,), float32)``: a rate-limited driver. Out-of-range values are clipped; NaN/inf raise.

    | Num | Action | Min | Max | Unit |
    |-----|--------|-----|-----|------|
    | 0 | steer rate d(delta)/dt / ``max_steer_rate`` (> 0 steers left) | -1 | 1 | - |
    | 1 | torque rate d(gamma_t)/dt / ``max_torque_rate`` (> 0 accelerates) | -1 | 1 | - |

    The rates are held over one control period (``control_period``, 0.05 s) and cut so that the steer stays in
    ``[-max_steer, max_steer]`` and the torque in ``[min_torque, max_torque]``; a positive torque is also capped by
    the engine power (eq. 33) inside the integrator and after each step.

    ## Observation Space
    ``Box(low, high, (27,), float32)``; the bounds are far outside what a car on the road reaches and the
    observation is clipped to them (only terminal states of crashed cars ever touch them).

    | Num | Observation | Min | Max | Unit |
    |-----|-------------|-----|-----|------|
    | 0 | speed V / 30 m/s | 0 | 5 | - |
    | 1 | drift angle beta | -pi | pi | rad |
    | 2 | yaw rate Omega / 2 rad/s | -10 | 10 | - |
    | 3 | rear longitudinal slip (omegaR r - Vx) / max(omegaR r, Vx, 1 m/s) | -2 | 2 | - |
    | 4 | front longitudinal slip, same for the front axle | -2 | 2 | - |
    | 5-8 | tyre forces fR, fF, sR, sF | -5 | 5 | M g |
    | 9-10 | vertical loads nR, nF | -1 | 2 | M g |
    | 11 | lateral offset sn / half-width (> 0 left; the road is [-1, 1]) | -5 | 5 | - |
    | 12-13 | rear / front axle offset (sn - b sin alpha, sn + a sin alpha) / half-width | -5 | 5 | - |
    | 14-15 | sin and cos of the heading alpha relative to the road | -1 | 1 | - |
    | 16 | steer delta / max_steer | -1 | 1 | - |
    | 17 | torque gamma_t / max_torque | min/max | 1 | - |
    | 18 | power-limit headroom (cap - gamma_t) / max_torque, clipped | 0 | 1 | - |
    | 19 | distance to go / road length | -1 | 2 | - |
    | 20-26 | road curvature K * 10 m at 0, 5, 10, 15, 20, 30, 40 m ahead | -10 max K | 10 max K | - |

    The raw state is ``info["state"]`` (and ``env.unwrapped.state``): the 14 states in MODEL.md order and SI units;
    the driver state is ``info["steer"]`` [rad] and ``info["torque"]`` [m].

    ## Rewards
    ``r = -dt + progress_weight * (min(ss', L) - min(ss, L)) / reference_speed - crash_penalty * [crashed]``.
    ``dt`` is the control period, or on the finishing step the part of it before the finish line, so the time term
    sums to the manoeuvre time T. The progress term is potential-based; it telescopes, so a finished episode's
    undiscounted return is exactly ``-T + progress_weight * L / reference_speed`` (L = 91.416 m; 4.571 s with the
    defaults). The parts are in ``info["reward_time"]``, ``info["reward_progress"]``, ``info["reward_penalty"]``.

    ## Starting State
    Table 3: V = 55 km/h on the centre line (sn = 0), aligned with the road (alpha = 0), no drift or yaw rate,
    free-rolling wheels, static loads (61 % front), zero tyre forces, steer and torque 0.
    ``reset(options=...)`` accepts ``speed`` [m/s], ``offset`` [m], ``heading`` [rad] for the nominal start, and
    ``speed_noise``, ``offset_noise``, ``heading_noise`` for uniform noise of that half-width around it
    (``uturn_env.RANDOM_START`` is the set the leaderboard uses); all off by default. For training curricula,
    ``distance`` [m] starts the car further down the road (ss = distance, in straight running: the trim state
    above at that ss, steer and torque 0) and ``distance_noise`` adds uniform noise of that half-width to it,
    clipped to [0, L): ``{"distance_noise": 30.0}`` starts half of the episodes at the start line and the rest spread
    over the first straight. ``info["t"]`` and the reward count from the reset either way. A start (after the noise)
    with the car centre or an axle centre off the road (offset sn, sn - b sin(alpha), sn + a sin(alpha) outside
    ``[-road.right_width, road.left_width]``) raises a ``ValueError``.

    ## Episode End
    Termination (``info["termination"]``):
    1. ``finished``: the car crossed ss = L. ``info`` then holds ``manoeuvre_time`` [s] (interpolated inside the
       step), ``exit_speed`` [m/s], ``exit_drift``, ``exit_yaw_rate``, ``exit_heading`` (MODEL.md §8: beta, Omega,
       alpha should be 0 at the exit).
    2. ``off_road``: an axle centre left the road (eqs. 34-35), ``crash_penalty`` applies (also to 3-6).
    3. ``stalled``: V < 1 m/s.
    4. ``spun_out``: |beta| > 90 deg.
    5. ``wrong_way``: ss < -5 m.
    6. ``diverged``: a state became non-finite (never observed; a guard against integrator failure).

    Truncation: the ``TimeLimit`` wrapper of the registered id, 400 steps (20 s at the default control period).

    ## Arguments
    >>> import gymnasium as gym
    >>> import uturn_env
    >>> env = gym.make("UTurn-v0", tyre=4, layout="awd")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, float(info["state"][0] * 3.6)
    ((27,), 55.0)
    >>> obs, reward, terminated, truncated, info = env.step(np.array([0.0, 1.0], dtype=np.float32))
    >>> round(reward, 6) == round(info["reward_time"] + info["reward_progress"], 6)
    True

    * ``tyre``: 1-4 (Table 1) or a :class:`uturn_env.Tyre`; ``layout``: "fwd", "rwd", "awd" or a
      :class:`uturn_env.Layout`; ``vehicle``: a :class:`uturn_env.Vehicle` (Table 2 by default); ``road``: a
      :class:`uturn_env.Road` (the U-turn by default).
    * ``limits`` (:class:`uturn_env.DriverLimits`) and the overrides ``max_steer`` [rad], ``max_steer_rate``
      [rad/s], ``max_torque_rate`` [m/s], ``max_torque`` [m]: driver limits (MODEL.md §9 defaults).
    * ``control_period`` [s] (0.05) and ``substeps`` (5 RK4 steps per control period).
    * ``progress_weight`` (1.0, 0 disables shaping), ``reference_speed`` [m/s] (20), ``crash_penalty`` [s] (10).
    * ``render_mode``: None, "rgb_array" or "human"; ``backend``: "auto", "c" (compiled) or "numpy".
    * ``trig``: how the compiled step computes sin, cos and atan: "libm" (default, the C library) or "vector" (the
      SIMD routines of :mod:`uturn_env.simd`, within 2 ulp, faster: results/bench_trig.txt; other last bits).

    ## Version History
    * v0: initial release.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 20}

    def __init__(
        self,
        tyre: TyreLike = 1,
        layout: LayoutLike = "awd",
        *,
        vehicle: Vehicle | None = None,
        road: Road | None = None,
        limits: DriverLimits | None = None,
        max_steer: float | None = None,
        max_steer_rate: float | None = None,
        max_torque_rate: float | None = None,
        max_torque: float | None = None,
        control_period: float = 0.05,
        substeps: int = 5,
        progress_weight: float = 1.0,
        reference_speed: float = 20.0,
        crash_penalty: float = 10.0,
        render_mode: str | None = None,
        backend: str = "auto",
        trig: str = DEFAULT_TRIG,
    ) -> None:
        limits = resolve_limits(limits, max_steer=max_steer, max_steer_rate=max_steer_rate,
                                max_torque_rate=max_torque_rate, max_torque=max_torque)
        self.model: Model = make_model(tyre, layout, vehicle, limits)
        if road is not None and not isinstance(road, Road):
            raise ValueError(f"road must be a uturn_env.Road, got {road!r}")
        self.road: Road = road or U_TURN
        self.control_period = check_positive("control_period", control_period)
        if not (isinstance(progress_weight, (int, float)) and math.isfinite(progress_weight) and progress_weight >= 0):
            raise ValueError(f"progress_weight must be a finite number >= 0, got {progress_weight!r}")
        self.progress_weight = float(progress_weight)
        self.reference_speed = check_positive("reference_speed", reference_speed)
        if not (isinstance(crash_penalty, (int, float)) and math.isfinite(crash_penalty) and crash_penalty >= 0):
            raise ValueError(f"crash_penalty must be a finite number >= 0, got {crash_penalty!r}")
        self.crash_penalty = float(crash_penalty)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"unknown render_mode {render_mode!r}: allowed are None, 'human', 'rgb_array'")
        self.render_mode = render_mode
        self.integrator = Integrator(self.model, self.road, self.control_period, substeps, backend, trig)

        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        low, high = episode.observation_bounds(self.model, self.road)
        self.observation_space = spaces.Box(np.array(low, np.float32), np.array(high, np.float32), dtype=np.float32)
        self._z = np.zeros((1, N_SIM))
        self._next = np.zeros((1, N_SIM))
        self._action = np.zeros((1, 2))
        self._action_row = self._action[0]
        self._obs = np.zeros((1, episode.OBSERVATION_SIZE))
        self._code, self._frac = np.zeros(1), np.zeros(1)
        self.time = 0.0
        self.path: list[tuple[float, float]] = []
        self._renderer: Any = None

    # ------------------------------------------------------------------ copies
    # ``pickle`` and ``copy.deepcopy`` carry the whole episode (simulator state, time, RNG, settings); the
    # integrator re-attaches its compiled library, a renderer window is not copied (a copy draws its own).
    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_renderer"] = None
        del state["_action_row"]  # a view into _action, rebuilt below
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._action_row = self._action[0]

    # ------------------------------------------------------------------ API
    @property
    def state(self) -> np.ndarray:
        """The 14 states, MODEL.md order, SI units (a copy)."""
        return self._z[0, :N_STATES].copy()

    @property
    def sim_state(self) -> np.ndarray:
        """The 14 states followed by steer [rad] and torque [m] (a copy)."""
        return self._z[0].copy()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._z[0] = start_state(options, self.np_random, self.model, self.road)
        self.time = 0.0
        self.path = []
        if self.render_mode is not None:
            self.path.append(self._position())
        if self.render_mode == "human":
            self.render()
        return self._observation(), self._info()

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict]:
        act = self._action_row
        act[0], act[1] = check_action(action)
        before_ss = float(self._z[0, SS])
        self.integrator.control(self._z, self._action, self._next, self._obs, self._code, self._frac)
        self._z, self._next = self._next, self._z
        code, frac = int(self._code[0]), float(self._frac[0])
        dt = self.control_period
        elapsed = frac * dt
        info_extra: dict[str, Any] = {}
        if code == episode.FINISHED:
            exit_values = self._next[0] + frac * (self._z[0] - self._next[0])
            info_extra = {"manoeuvre_time": self.time + elapsed, "exit_speed": float(exit_values[V]),
                          "exit_drift": float(exit_values[BETA]), "exit_yaw_rate": float(exit_values[OMEGA]),
                          "exit_heading": float(exit_values[ALPHA])}
        self.time += elapsed
        reward_time, reward_progress, reward_penalty = episode.step_reward(
            before_ss, float(self._z[0, SS]), code, frac, dt, self.road, self.progress_weight, self.reference_speed,
            self.crash_penalty, MATH)
        reward = reward_time + reward_progress + reward_penalty

        if self.render_mode is not None:
            self.path.append(self._position())
        if self.render_mode == "human":
            self.render()
        z = self._z[0]
        info = {"state": z[:N_STATES].copy(), "steer": float(z[STEER]), "torque": float(z[TORQUE]), "t": self.time,
                "reward_time": reward_time, "reward_progress": reward_progress, "reward_penalty": reward_penalty,
                "termination": episode.TERMINATION_NAMES[code]}
        if info_extra:
            info.update(info_extra)
        return self._obs[0].astype(np.float32), reward, code != episode.RUNNING, False, info

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        if self._renderer is None:
            from .render import Renderer

            self._renderer = Renderer(self.road, self.model, human=self.render_mode == "human")
        return self._renderer.draw(self._z[0], self.path, self.time)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------ helpers
    def _observation(self) -> np.ndarray:
        return self.integrator.observe(self._z)[0].astype(np.float32)

    def _info(self) -> dict[str, Any]:
        z = self._z[0]
        return {"state": z[:N_STATES].copy(), "steer": float(z[STEER]), "torque": float(z[TORQUE]), "t": self.time}

    def _position(self) -> tuple[float, float]:
        x, y = self.road.to_global(np.array([self._z[0, SS]]), np.array([self._z[0, SN]]))
        return float(x[0]), float(y[0])


def check_action(action: Any) -> tuple[float, float]:
    """The two action components as floats; a clear error for a bad shape or NaN/inf (clipping is the step's)."""
    if type(action) is np.ndarray and action.shape == (2,):  # fast path
        a0, a1 = action.tolist()
        if math.isfinite(a0) and math.isfinite(a1):
            return a0, a1
    try:
        arr = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"action must be 2 numbers in [-1, 1], got {action!r}") from err
    if arr.shape != (2,):
        raise ValueError(f"action must have shape (2,) (steer rate, torque rate), got shape {arr.shape}: {action!r}")
    a0, a1 = float(arr[0]), float(arr[1])
    if not (math.isfinite(a0) and math.isfinite(a1)):
        raise ValueError(f"action must be finite, got {action!r}")
    return a0, a1


def start_conditions(options: dict[str, Any] | None, rng: np.random.Generator,
                     road_length: float = U_TURN.length) -> tuple[float, float, float, float]:
    """(speed [m/s], offset [m], heading [rad], distance ss [m]) of a reset, from Table 3 and ``options`` (see
    UTurnEnv). The random draws of speed/offset/heading come first and do not depend on the distance options, so
    ``RANDOM_START`` resets are the same with or without them."""
    options = dict(options or {})
    unknown = set(options) - _RESET_KEYS
    if unknown:
        raise ValueError(f"unknown reset option(s) {sorted(unknown)}: allowed are {sorted(_RESET_KEYS)}")
    for key, value in options.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"reset option {key!r} must be a finite number, got {value!r}")
        if key.endswith("_noise") and value < 0:
            raise ValueError(f"reset option {key!r} must be >= 0, got {value!r}")
    speed = float(options.get("speed", START_SPEED))
    offset = float(options.get("offset", 0.0))
    heading = float(options.get("heading", 0.0))
    distance = float(options.get("distance", 0.0))
    if not 0.0 <= distance < road_length:
        raise ValueError(f"reset option 'distance' must be in [0, {road_length:g}) m, got {distance!r}")
    noise = [float(options.get(k, 0.0)) for k in ("speed_noise", "offset_noise", "heading_noise")]
    if any(noise):
        du, dn, da = rng.uniform(-1.0, 1.0, 3) * noise
        speed, offset, heading = speed + du, offset + dn, heading + da
    distance_noise = float(options.get("distance_noise", 0.0))
    if distance_noise:
        distance = min(max(distance + rng.uniform(-1.0, 1.0) * distance_noise, 0.0), road_length - 1.0)
    if speed < 2 * episode.STALL_SPEED:
        raise ValueError(f"start speed must be >= {2 * episode.STALL_SPEED} m/s, got {speed!r}")
    return speed, offset, heading, distance


def start_state(options: dict[str, Any] | None, rng: np.random.Generator, model: Model, road: Road) -> list[float]:
    """The simulator row of a reset (the 14 states, then steer and torque): the trim state of
    :func:`start_conditions` at its distance down the road, steer and torque 0."""
    speed, offset, heading, distance = start_conditions(options, rng, road.length)
    check_start_on_road(offset, heading, model, road)
    return trim_state(speed, model, sn=offset, alpha=heading, ss=distance) + [0.0, 0.0]


def check_start_on_road(offset: float, heading: float, model: Model, road: Road) -> None:
    """A clear error for a start whose car centre or an axle centre (eqs. 34-35) is off the road: such an episode
    would end in its first step. The edges themselves are on the road, as for the termination rule."""
    z = [0.0] * N_STATES
    z[SN], z[ALPHA] = offset, heading
    rear, front = episode.axle_offsets(z, model, MATH)
    low, high = -road.right_width, road.left_width
    points = {"car centre": offset, "rear axle": rear, "front axle": front}
    off = [f"{name} at {value:.4g} m" for name, value in points.items() if not low <= value <= high]
    if off:
        raise ValueError(f"reset start off the road (offset {offset!r} m, heading {heading!r} rad): "
                         f"{', '.join(off)}; the car centre and both axles must be within [{low:g}, {high:g}] m "
                         "(sn - b sin(heading), sn + a sin(heading) for the axles)")
