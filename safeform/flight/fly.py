"""Fly a run folder's plan on rotorpy's rigid-body quadrotor and judge what flew.

World frame: ENU (x east, y north, z up), metres; the ground is the plane z = ``ground``
(:func:`ground_level`). Each vehicle is simulated in rotorpy's frame with the ground at its
z = 0 (ENU shifted up by ``-ground``); everything safeform records is ENU. rotorpy's ground
contact is off: its clamp holds the position at z <= 1 mm while the vertical velocity
integrates, so a vehicle leaves the ground at 0.1 m/s (a 10 m/s^2 jump in the record at
100 Hz) and stops dead on touchdown. On the ground a vehicle idles at hover thrust (the
rotors start at hover speed), and the arena check fails any row below the ground.

Each agent flies, on one clock from t = 0 (s):

1. rests on the ground below its start for ``REST`` s;
2. climbs vertically to its start on a quintic (rest to rest, within half the plan's
   z limits);
3. hovers there until the common start time ``t_start`` (the last climb's end plus
   ``SETTLE`` s): the plan's t = 0;
4. flies the plan: the reference is the record's p (linear between rows), v and the
   acceleration Delta v / dt of the row (so a run with ``record_every`` > 1, whose
   acceleration is unknown, is refused);
5. brakes to rest at the plan's a_max per axis (a plan may end at speed), hovers
   ``SETTLE`` s, descends vertically on a quintic and rests on the ground.

Dynamics and control: rotorpy's ``Multirotor`` (rigid body, rotor dynamics with the
motor time constant, rotor and parasitic drag: ``aero=True``) and its
``SE3Control`` at rotorpy's own rate (:data:`RATE`, the 100 Hz of rotorpy's
``Environment``; the dynamics integrate each 10 ms step with solve_ivp's RK45). The
controller receives the reference ``delay`` s late (default: the scenario's tau). What the
controller does with it (:class:`TrackingController`), beyond rotorpy's SE3Control:

* a predictor: it extrapolates the late reference to now, p + v tau + a tau^2 / 2 and
  v + a tau (no future information: the acceleration it uses is tau old too);
* drag feedforward: the rotor drag of the model at the current rotor speeds and the
  reference velocity, added to the acceleration feedforward;
* a motor lead: the rotor-speed command is led by ``motor_lead`` x tau_m d/dt of itself
  (a first-order motor model inverted in part), clipped by rotorpy to the rotor limits.

The flown record (:func:`flown_trajectory`) is in the trajectory contract
(:mod:`safeform.sim.trajectory`) at dt = 1 / RATE: p is rotorpy's position, v the secant
(p[k+1] - p[k]) / dt, so that ``p[k+1] = p[k] + dt v[k]`` holds as the audit requires.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from safeform.errors import RunDirError, UsageError
from safeform.flight.vehicles import G, VEHICLES, Envelope, Vehicle, envelope
from safeform.sim.trajectory import Trajectory
from safeform.world.scenario import Scenario

#: Hz: rotorpy's own simulation rate (rotorpy.environments.Environment's sim_rate default).
RATE = 100.0
#: s on the ground before take-off and after landing.
REST = 0.5
#: s of hover at the start before the common start time, and after braking before landing.
SETTLE = 1.0
#: m: the default tracking tolerance (the issue's target) when the plan carries no
#: ``limits.tracking_margin``.
DEFAULT_TOLERANCE = 0.05
#: m: how far below the ground or outside the box a row may be before it counts as out
#: (a vehicle resting on the ground idles at z = ground within numerical noise).
ARENA_TOL = 1e-3
#: Phase codes of the flight schedule.
PHASES = ("ground", "climb", "hover", "plan", "brake", "hover_end", "descend", "landed")


# ---- the reference ---------------------------------------------------------------------


def ground_level(traj: Trajectory, scenario: Scenario) -> float:
    """The ground's height, m (ENU): the highest plane at most z = 0 that no safety sphere
    of the plan crosses, min(0, min over the record of z - R_S)."""
    return float(min(0.0, float(np.min(traj.p[..., 2])) - float(scenario.limits.R_S)))


def _quintic(a: np.ndarray, b: np.ndarray, T: float, s: np.ndarray):
    """Rest-to-rest quintic from a to b (3,) over T s, sampled at times s (m,) in [0, T]:
    p, v, acc each (m, 3)."""
    u = np.clip(s / T, 0.0, 1.0)[:, None]
    d = (b - a)[None, :]
    return (a + d * (10 * u**3 - 15 * u**4 + 6 * u**5), d * (30 * u**2 - 60 * u**3 + 30 * u**4) / T,
            d * (60 * u - 180 * u**2 + 120 * u**3) / T**2)


def _quintic_time(h: float, v_lim: float, a_lim: float) -> float:
    """Duration (s) of a quintic over h m that peaks at half of v_lim and a_lim (at least 1 s)."""
    return max(1.0, 1.875 * h / (0.5 * v_lim), math.sqrt(5.7735 * h / (0.5 * a_lim)))


@dataclass
class Schedule:
    """The reference every vehicle is given, on the flight clock.

    t (K,) s from 0, a multiple of 1 / RATE; p, v, a (K, n, 3) in m, m/s, m/s^2 (ENU);
    phase (K, n) int8 (index into :data:`PHASES`); t_start: the plan's t = 0 on this
    clock, s; plan_rows: (K,) bool, the rows t_start <= t <= t_start + plan duration;
    ground: z of the ground, m; ground_points, start, stop (n, 3): where each vehicle
    takes off, where the plan starts, where it came to rest after braking.
    """

    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    phase: np.ndarray
    t_start: float
    plan_rows: np.ndarray
    ground: float
    ground_points: np.ndarray
    start: np.ndarray
    stop: np.ndarray


def plan_reference(traj: Trajectory, tau: np.ndarray):
    """The plan's reference at plan times tau (m,) s: p linear between rows, v of the row,
    the row's acceleration (v[k] - v[k-1]) / dt; each (m, n, 3). A time before the first
    row takes the first row, one after the last row the last row (p is not extrapolated)."""
    dt = float(traj.dt)
    k = np.clip(np.floor((tau - float(traj.t[0])) / dt + 1e-9).astype(int), 0, traj.T - 1)
    frac = np.where(k < traj.T - 1, np.clip(tau - traj.t[k], 0.0, dt), 0.0)[:, None, None]
    acc = (traj.v - traj.v_before()) / dt
    return traj.p[k] + frac * traj.v[k], traj.v[k], acc[k]


def build_schedule(traj: Trajectory, scenario: Scenario, rate: float = RATE) -> Schedule:
    """The whole flight's reference (see the module docstring) for every agent.

    Raises:
        UsageError: the record has fewer than two rows.
    """
    if traj.T < 2:
        raise UsageError("trajectory: the record has fewer than two rows; there is nothing to fly")
    h = 1.0 / rate
    lim = scenario.limits
    v_lim, a_lim = np.asarray(lim.v_max, float), np.asarray(lim.a_max, float)
    n = traj.n
    ground = ground_level(traj, scenario)
    start = np.asarray(traj.p[0], float)
    gpts = start.copy()
    gpts[:, 2] = ground
    climb = np.array([_quintic_time(start[i, 2] - ground, v_lim[2], a_lim[2]) for i in range(n)])
    t_start = h * math.ceil((REST + climb.max() + SETTLE) / h - 1e-9)
    t_plan = float(traj.t[-1] - traj.t[0])
    # braking from the plan's last velocity at a_max per axis
    v_end = np.asarray(traj.v[-1], float)  # the reference's velocity at the last row
    p_end = np.asarray(traj.p[-1], float)
    t_brake = np.abs(v_end) / a_lim  # (n, 3)
    stop = p_end + v_end * t_brake - 0.5 * np.sign(v_end) * a_lim * t_brake**2
    tb = t_brake.max(axis=1)
    descend = np.array([_quintic_time(stop[i, 2] - ground, v_lim[2], a_lim[2]) for i in range(n)])
    t_end = t_start + t_plan + (tb + SETTLE + descend).max() + REST
    K = int(math.ceil(t_end / h - 1e-9)) + 1
    t = np.arange(K) * h
    p = np.empty((K, n, 3))
    v = np.zeros((K, n, 3))
    a = np.zeros((K, n, 3))
    phase = np.zeros((K, n), np.int8)
    plan_rows = (t >= t_start - 1e-9) & (t <= t_start + t_plan + 1e-9)
    pp, pv, pa = plan_reference(traj, t[plan_rows] - t_start + float(traj.t[0]))
    p[plan_rows], v[plan_rows], a[plan_rows] = pp, pv, pa
    phase[plan_rows] = PHASES.index("plan")
    before = t < t_start - 1e-9
    after = t > t_start + t_plan + 1e-9
    for i in range(n):
        s = t[before]
        cp, cv, ca = _quintic(gpts[i], start[i], climb[i], s - REST)
        p[before, i], v[before, i], a[before, i] = cp, cv, ca
        phase[before, i] = np.where(s < REST, PHASES.index("ground"),
                                    np.where(s < REST + climb[i], PHASES.index("climb"), PHASES.index("hover")))
        s = t[after] - (t_start + t_plan)  # time since the plan's end
        sb = np.minimum(s[:, None], t_brake[i][None, :])
        bp = p_end[i] + v_end[i] * sb - 0.5 * np.sign(v_end[i]) * a_lim * sb**2
        bv = v_end[i] - np.sign(v_end[i]) * a_lim * sb
        ba = np.where(s[:, None] < t_brake[i][None, :], -np.sign(v_end[i]) * a_lim, 0.0)
        land = s >= tb[i] + SETTLE
        dp, dv, da = _quintic(stop[i], np.array([stop[i, 0], stop[i, 1], ground]), descend[i],
                              s - tb[i] - SETTLE)
        p[after, i] = np.where(land[:, None], dp, bp)
        v[after, i] = np.where(land[:, None], dv, bv)
        a[after, i] = np.where(land[:, None], da, ba)
        phase[after, i] = np.select([s < tb[i], s < tb[i] + SETTLE, s < tb[i] + SETTLE + descend[i]],
                                    [PHASES.index("brake"), PHASES.index("hover_end"), PHASES.index("descend")],
                                    PHASES.index("landed"))
    return Schedule(t=t, p=p, v=v, a=a, phase=phase, t_start=t_start, plan_rows=plan_rows, ground=ground,
                    ground_points=gpts, start=start, stop=stop)


# ---- the controller ---------------------------------------------------------------------


class TrackingController:
    """rotorpy's SE3Control with a delay predictor, drag feedforward and a motor lead.

    ``update(state, p, v, a, tau)`` takes rotorpy's state dict (in rotorpy's frame) and the
    reference (3,) arrays as the controller received them, ``tau`` s late, and returns
    rotorpy's control dict plus ``"demand"``: the rotor speeds (4,) rad/s the SE3 law asked
    for before the lead, and ``"sent"``: those sent to the motors before rotorpy's clip.
    """

    def __init__(self, vehicle: Vehicle, params: dict, rate: float = RATE, predict: bool = True):
        from rotorpy.controllers.quadrotor_control import SE3Control

        self.se3 = SE3Control(params)
        self.se3.kp_pos = np.asarray(vehicle.kp_pos, float)
        self.se3.kd_pos = np.asarray(vehicle.kd_pos, float)
        self.se3.kp_att = float(vehicle.kp_att)
        self.se3.kd_att = float(vehicle.kd_att)
        self.params = params
        self.lead = float(vehicle.motor_lead) * float(params["tau_m"]) * rate
        self.predict = predict
        self.drag = np.array([params.get("k_d", 0.0), params.get("k_d", 0.0), params.get("k_z", 0.0)]) / params["mass"]
        self._prev: np.ndarray | None = None

    def update(self, t: float, state: dict, p: np.ndarray, v: np.ndarray, a: np.ndarray, tau: float) -> dict:
        """The control for rotorpy's ``Multirotor.step`` at time t (s); see the class docstring."""
        from scipy.spatial.transform import Rotation

        if self.predict and tau > 0:
            p, v = p + v * tau + 0.5 * a * tau**2, v + a * tau
        R = Rotation.from_quat(state["q"]).as_matrix()
        drag = R @ (float(np.sum(state["rotor_speeds"])) * self.drag * (R.T @ v))
        flat = {"x": p, "x_dot": v, "x_ddot": a + drag, "x_dddot": np.zeros(3), "x_ddddot": np.zeros(3),
                "yaw": 0.0, "yaw_dot": 0.0}
        u = self.se3.update(t, state, flat)
        demand = np.asarray(u["cmd_motor_speeds"], float)
        sent = demand if self._prev is None else demand + self.lead * (demand - self._prev)
        self._prev = demand
        u["cmd_motor_speeds"] = sent
        u["demand"], u["sent"] = demand, sent
        return u


# ---- the flight -------------------------------------------------------------------------


@dataclass
class Flight:
    """A flown plan.

    Attributes:
        schedule: the reference (:class:`Schedule`).
        p, vel (K, n, 3): rotorpy's position (ENU, m) and velocity (m/s) at the rows.
        q (K, n, 4): attitude quaternion [x, y, z, w] (body to world).
        thrust (K, n): collective thrust from the rotor speeds, k_eta sum omega^2, N.
        tilt (K, n): angle between the body z axis and up, rad.
        demand_excess (K, n): by how much the SE3 law's rotor-speed demand left
            [omega_min, omega_max], rad/s (0 inside); sent_excess the same for the command
            sent to the motors (after the lead); demand_low (K, n) bool: the demand was
            below omega_min (a rotor asked to push downwards) rather than above omega_max.
        reference_thrust (K, n): ||m (a_ref + g e_z) + D v_ref||, N: the thrust the
            reference needs, D the rotor drag at hover rotor speed (n_rotors omega_h k_d, k_z).
        vehicle, envelope, delay (s), predict, rate (Hz), wall_time (s).
        scenario: what the flown record is judged against (:func:`flight_scenario`).
        diverged: {agent name: flight time (s) of its first non-finite state}; its rows
            from there on are NaN.
    """

    schedule: Schedule
    p: np.ndarray
    vel: np.ndarray
    q: np.ndarray
    thrust: np.ndarray
    tilt: np.ndarray
    demand_excess: np.ndarray
    sent_excess: np.ndarray
    reference_thrust: np.ndarray
    demand_low: np.ndarray
    vehicle: Vehicle
    envelope: Envelope
    delay: float
    predict: bool
    rate: float
    wall_time: float
    scenario: Scenario
    diverged: dict


def check_flyable(traj: Trajectory, where: str = "trajectory.npz") -> None:
    """Refuse a record that cannot be flown.

    Raises:
        RunDirError: ``record_every`` > 1 (the acceleration between rows is unknown), or a
            non-finite state.
    """
    if int(traj.record_every) > 1:
        raise RunDirError(f"{where}: record_every = {int(traj.record_every)}: a run recorded with record_every > 1 "
                          "keeps only every k-th step, so its acceleration is unknown; plan again with "
                          "simulation.record_every: 1 to fly it")
    row = traj.first_non_finite_row()
    if row is not None:
        raise RunDirError(f"{where}: the state diverged (NaN, infinity or beyond 1e100) at row {row}; "
                          "a diverged plan cannot be flown")


def fly(traj: Trajectory, scenario: Scenario, vehicle: str | Vehicle = "crazyflie", *, delay: float | None = None,
        predict: bool = True, rate: float = RATE, progress=None) -> Flight:
    """Fly every agent's reference through rotorpy (see the module docstring).

    Args:
        traj: the plan's record (record_every 1).
        scenario: the scenario that ran.
        vehicle: a name of :data:`VEHICLES` or a :class:`Vehicle`.
        delay: how late the controller receives the reference, s (default the scenario's
            tau; rounded to whole steps of 1 / rate).
        predict: the controller extrapolates the late reference to now.
        rate: controller and dynamics rate, Hz.
        progress: called as ``progress(done, total)`` after each agent.

    Raises:
        RunDirError: the record cannot be flown (:func:`check_flyable`).
        UsageError: an unknown vehicle, or a negative delay.
    """
    try:
        from rotorpy.vehicles.multirotor import Multirotor
    except ImportError:
        raise UsageError("safeform fly needs rotorpy, which is not installed: pip install -e '.[flight]'") from None

    check_flyable(traj)
    veh = VEHICLES.get(vehicle) if isinstance(vehicle, str) else vehicle
    if veh is None:
        raise UsageError(f"--vehicle: unknown vehicle {vehicle!r}; known: {', '.join(VEHICLES)}")
    delay = float(scenario.planner.tau) if delay is None else float(delay)
    if not (math.isfinite(delay) and delay >= 0):
        raise UsageError(f"--delay: {delay} is not a non-negative number of seconds")
    params = dict(veh.quad_params())
    env = envelope(veh, params)
    sch = build_schedule(traj, scenario, rate)
    K, n = sch.p.shape[:2]
    h = 1.0 / rate
    lag = int(round(delay * rate))
    judged_by = flight_scenario(scenario, sch, veh, env, rate, lag * h)  # fails before the flight, not after
    shift = np.array([0.0, 0.0, -sch.ground])  # ENU -> rotorpy's frame (its ground at z = 0)
    P = np.empty((K, n, 3))
    V = np.empty((K, n, 3))
    Q = np.empty((K, n, 4))
    W = np.empty((K, n, 4))
    dem = np.zeros((K, n))
    low = np.zeros((K, n), bool)
    sent = np.zeros((K, n))
    w_min, w_max = float(params["rotor_speed_min"]), float(params["rotor_speed_max"])
    diverged: dict[str, float] = {}
    t0 = time.perf_counter()
    for i in range(n):
        state = {"x": sch.p[0, i] + shift, "v": np.zeros(3), "q": np.array([0.0, 0.0, 0.0, 1.0]), "w": np.zeros(3),
                 "wind": np.zeros(3), "rotor_speeds": np.full(4, env.hover_speed)}
        body = Multirotor(params, initial_state=state, control_abstraction="cmd_motor_speeds", aero=True,
                          enable_ground=False)
        ctl = TrackingController(veh, params, rate, predict)
        for k in range(K):
            if not all(np.isfinite(state[key]).all() for key in ("x", "v", "q", "w", "rotor_speeds")):
                diverged[str(traj.names[i])] = float(sch.t[k])
                for arr in (P, V, Q, W):
                    arr[k:, i] = np.nan
                break
            P[k, i], V[k, i], Q[k, i], W[k, i] = state["x"] - shift, state["v"], state["q"], state["rotor_speeds"]
            kr = max(k - lag, 0)
            u = ctl.update(sch.t[k], state, sch.p[kr, i] + shift, sch.v[kr, i], sch.a[kr, i], (k - kr) * h)
            dem[k, i] = max(0.0, float(np.max(u["demand"])) - w_max, w_min - float(np.min(u["demand"])))
            low[k, i] = float(np.min(u["demand"])) < w_min
            sent[k, i] = max(0.0, float(np.max(u["sent"])) - w_max, w_min - float(np.min(u["sent"])))
            if k + 1 < K:
                state = body.step(state, u, h)
        if progress is not None:
            progress(i + 1, n)
    wall = time.perf_counter() - t0
    from scipy.spatial.transform import Rotation

    zb = Rotation.from_quat(Q.reshape(-1, 4)).as_matrix()[:, :, 2].reshape(K, n, 3)
    tilt = np.arccos(np.clip(zb[..., 2], -1.0, 1.0))
    thrust = float(params["k_eta"]) * np.sum(W**2, axis=2)
    drag = np.array([params.get("k_d", 0.0), params.get("k_d", 0.0), params.get("k_z", 0.0)])
    need = env.mass * (sch.a + np.array([0.0, 0.0, G])) + int(params["num_rotors"]) * env.hover_speed * drag * sch.v
    return Flight(schedule=sch, p=P, vel=V, q=Q, thrust=thrust, tilt=tilt, demand_excess=dem, sent_excess=sent,
                  reference_thrust=np.linalg.norm(need, axis=2), demand_low=low, vehicle=veh, envelope=env, delay=lag * h,
                  predict=predict, rate=rate, wall_time=wall, scenario=judged_by, diverged=diverged)


# ---- the flown record and its judgement --------------------------------------------------


def flown_trajectory(flight: Flight, plan: Trajectory) -> Trajectory:
    """The flight in the trajectory contract, dt = 1 / rate (see the module docstring).

    v_nom is the reference velocity the controller was given (tau late); filter is
    ``fly:<vehicle>``; the filter's arrays are zero (no filter flew); target is the plan's
    last target, subgoals are the plan's on the flight clock.
    """
    sch = flight.schedule
    K = len(sch.t)
    h = 1.0 / flight.rate
    v = np.zeros_like(flight.p)
    v[:-1] = np.diff(flight.p, axis=0) / h
    lag = int(round(flight.delay * flight.rate))
    v_nom = np.concatenate([np.repeat(sch.v[:1], lag, axis=0), sch.v[:K - lag]])[:K] if lag else sch.v.copy()
    z = np.zeros(K)
    return Trajectory(
        t=sch.t.copy(), p=flight.p.copy(), v=v, v_nom=v_nom, names=np.asarray(plan.names), leader=int(plan.leader),
        offsets=np.asarray(plan.offsets, float), dt=h, filter=f"fly:{flight.vehicle.name}",
        filter_status=np.zeros(K, np.int8), slack=z.copy(), active_rows=np.zeros(K, np.int32),
        intervention=np.max(np.linalg.norm(v - v_nom, axis=2), axis=1), solver_iterations=np.zeros(K, np.int32),
        solve_time=z.copy(), target=np.repeat(np.asarray(plan.target, float)[-1:], K, axis=0),
        subgoal_t=np.asarray(plan.subgoal_t, float) - float(plan.t[0]) + sch.t_start,
        subgoals=np.asarray(plan.subgoals, float), record_every=1, filter_reason=np.zeros(K, np.int8))


def flight_scenario(scenario: Scenario, schedule: Schedule, vehicle: Vehicle, env: Envelope, rate: float,
                    delay: float) -> Scenario:
    """The scenario the flown record is audited against (``FLY_DIR/scenario.yaml``).

    The plan's, with R_S = the vehicle's physical radius, v_max = the model's top speed and
    a_max = the airframe's acceleration per axis (:class:`~safeform.flight.vehicles.Envelope`),
    tracking_margin 0, dt = 1 / rate, tau = the flight's delay (s), and every agent starting
    where it takes off. Obstacles, R_C, the pairs and the formation are the plan's; the
    planner section is kept for the record only (nothing is planned).

    Raises:
        RunDirError: the flight cannot be judged against it (e.g. a take-off point inside an
            obstacle); the message names the field.
    """
    from safeform.errors import ScenarioError
    from safeform.world.scenario import scenario_from_dict

    data = scenario.model_dump(by_alias=True, mode="json")
    data["name"] = f"{scenario.name}-fly-{vehicle.name}"
    for agent, g in zip(data["agents"], schedule.ground_points):
        agent["initial_position"] = [float(x) for x in g]
    data["limits"].update(R_S=float(env.radius), v_max=[float(env.v_top)] * 3, a_max=[float(x) for x in env.a_max],
                          tracking_margin=0.0)
    data["simulation"].update(dt=1.0 / rate, t_max=float(schedule.t[-1]) + 1.0 / rate, record_every=1)
    data["planner"].update(tau=float(delay), check_delay_bound=False)
    try:
        return scenario_from_dict(data)
    except ScenarioError as exc:
        raise RunDirError(f"scenario.yaml: the flight of {vehicle.name} cannot be judged against this scenario: "
                          f"{exc}") from None


def _intervals(mask: np.ndarray, value: np.ndarray, t: np.ndarray, gap: int = 1) -> list[dict]:
    """Runs of True in mask (K,) joined across gaps of up to ``gap`` rows: start, end (s),
    steps, and the peak of value (K,) with its time."""
    idx = np.flatnonzero(mask)
    if not len(idx):
        return []
    cuts = np.flatnonzero(np.diff(idx) > gap + 1)
    out = []
    for seg in np.split(idx, cuts + 1):
        j = seg[np.argmax(value[seg])]
        out.append({"start": float(t[seg[0]]), "end": float(t[seg[-1]]), "steps": int(len(seg)),
                    "peak": float(value[j]), "peak_time": float(t[j])})
    return out


def position_error(flight: Flight) -> np.ndarray:
    """||p_flown - p_ref|| on the flight clock, (K, n) m; infinite where the flight diverged."""
    with np.errstate(invalid="ignore"):
        err = np.linalg.norm(flight.p - flight.schedule.p, axis=2)
    return np.where(np.isfinite(err), err, np.inf)


def tracking_summary(flight: Flight, plan: Trajectory, tolerance: float) -> dict:
    """Per-agent tracking over the plan's time span, and the airframe against its limits.

    Returns a JSON-ready dict: ``agents`` {name: max_error, max_error_time, rms_error (m,
    ||p_flown - p_plan|| over the plan's span), peak_tilt_deg, peak_thrust (N), and the
    same over the whole flight}, the limits (tilt_max_deg, thrust_max), the tolerance and
    ``cannot_follow``: the events in which a vehicle could not follow (see
    :func:`follow_events`).
    """
    sch = flight.schedule
    names = [str(x) for x in np.asarray(plan.names)]
    rows = sch.plan_rows
    err = position_error(flight)
    env = flight.envelope
    agents = {}
    for i, name in enumerate(names):
        e = err[rows, i]
        j = int(np.argmax(e))
        agents[name] = {
            "max_error": float(e[j]), "max_error_time": float(sch.t[rows][j] - sch.t_start),
            "rms_error": float(np.sqrt(np.mean(e**2))),
            "max_error_whole_flight": float(err[:, i].max()),
            "peak_tilt_deg": float(np.degrees(flight.tilt[rows, i].max())),
            "peak_tilt_deg_whole_flight": float(np.degrees(flight.tilt[:, i].max())),
            "peak_thrust": float(flight.thrust[rows, i].max()),
            "peak_thrust_whole_flight": float(flight.thrust[:, i].max()),
            "peak_thrust_fraction": float(flight.thrust[:, i].max() / env.thrust_max),
        }
    return {
        "tolerance": tolerance,
        "max_error": max(a["max_error"] for a in agents.values()),
        "rms_error": float(np.sqrt(np.mean(err[rows] ** 2))),
        "tilt_max_deg": float(np.degrees(env.tilt_max)),
        "thrust_max": env.thrust_max,
        "agents": agents,
        "error_definition": "||p_flown(t) - p_plan(t)||, m, at every flight row of the plan's time span "
                            "(take-off and landing excluded); the plan's t = 0 is the common start time",
    }


def follow_events(flight: Flight, plan: Trajectory, tolerance: float) -> list[dict]:
    """Every interval in which a vehicle could not follow, never merged away.

    Kinds: ``reference_beyond_airframe`` (the reference needs more thrust than the rotors
    give, m ||a + g e_z + drag(v)|| > T_max; peak in N and its share of T_max, and the
    reference acceleration there), ``reference_needs_negative_thrust`` (a_z < -g),
    ``thrust_saturated`` (the SE3 law asked the rotors for speeds outside their limits;
    peak excess in rad/s; ``sides``: above omega_max and/or below omega_min), ``motor_command_clipped`` (the led command was clipped, the law's
    own demand was not), ``tracking_error`` (||p_flown - p_plan|| > tolerance in the plan's
    span; peak in m), ``diverged`` (the state became non-finite; from then on). Each: agent, kind, start, end (s on the plan's clock, negative before
    its t = 0), steps, peak, peak_time, detail.
    """
    sch = flight.schedule
    names = [str(x) for x in np.asarray(plan.names)]
    t_plan = sch.t - sch.t_start
    env = flight.envelope
    err = position_error(flight)
    out: list[dict] = []
    for i, name in enumerate(names):
        checks = [
            ("reference_beyond_airframe", flight.reference_thrust[:, i] > env.thrust_max * (1 + 1e-9),
             flight.reference_thrust[:, i], "N of thrust needed, T_max = {:.4g} N".format(env.thrust_max)),
            ("reference_needs_negative_thrust", sch.a[:, i, 2] < -G, -sch.a[:, i, 2], "m/s^2 downward, beyond g"),
            ("thrust_saturated", flight.demand_excess[:, i] > 0, flight.demand_excess[:, i],
             "rad/s beyond the rotor speed limits (the SE3 law's demand)"),
            ("motor_command_clipped", (flight.sent_excess[:, i] > 0) & (flight.demand_excess[:, i] <= 0),
             flight.sent_excess[:, i], "rad/s of the led command clipped to the rotor limits"),
            ("tracking_error", sch.plan_rows & (err[:, i] > tolerance), err[:, i],
             f"m from the plan, tolerance {tolerance:g} m"),
        ]
        if name in flight.diverged:
            t_div = flight.diverged[name] - sch.t_start
            out.append({"agent": name, "kind": "diverged", "start": t_div, "end": float(t_plan[-1]),
                        "steps": int(np.sum(~np.isfinite(flight.p[:, i, 0]))), "peak": math.inf, "peak_time": t_div,
                        "unit_detail": "the rigid-body state became NaN or infinite", "phase": "diverged"})
        for kind, mask, value, unit in checks:
            for iv in _intervals(mask, value, t_plan):
                j = min(int(round((iv["peak_time"] + sch.t_start) * flight.rate)), len(sch.t) - 1)
                ev = {"agent": name, "kind": kind, **iv, "unit_detail": unit,
                      "phase": PHASES[int(sch.phase[j, i])]}
                if kind == "thrust_saturated":
                    rows = slice(int(round((iv["start"] + sch.t_start) * flight.rate)),
                                 int(round((iv["end"] + sch.t_start) * flight.rate)) + 1)
                    low = flight.demand_low[rows, i]
                    ev["sides"] = (["above omega_max"] if (~low & (flight.demand_excess[rows, i] > 0)).any() else []) + \
                        (["below omega_min"] if low.any() else [])
                if kind == "reference_beyond_airframe":
                    ev["thrust_fraction"] = iv["peak"] / env.thrust_max
                    ev["reference_acceleration"] = [float(x) for x in sch.a[j, i]]
                out.append(ev)
    return out


def arena_check(flight: Flight, scenario: Scenario, plan: Trajectory) -> dict:
    """The arena: above the ground (the vehicle's centre at or above ``ground``, where it
    rests on take-off and landing) and inside the box of the plan's and the flight
    reference's positions (braking after the plan included) grown by R_S (x, y and up),
    the physical sphere included. Returns limits, worst margin (m), when,
    who, and the number of rows out."""
    r = flight.envelope.radius
    R_S = float(scenario.limits.R_S)
    ref = flight.schedule.p
    lo = np.minimum(np.min(plan.p, axis=(0, 1)), np.min(ref, axis=(0, 1))) - R_S
    hi = np.maximum(np.max(plan.p, axis=(0, 1)), np.max(ref, axis=(0, 1))) + R_S
    lo[2] = flight.schedule.ground
    p = flight.p
    m_lo = p - lo - np.array([r, r, 0.0])
    m_hi = hi - p - r
    with np.errstate(invalid="ignore"):
        margin = np.minimum(m_lo.min(axis=2), m_hi.min(axis=2))  # (K, n)
    margin = np.where(np.isfinite(margin), margin, -np.inf)  # a diverged vehicle is out
    k, i = np.unravel_index(int(np.argmin(margin)), margin.shape)
    names = [str(x) for x in np.asarray(plan.names)]
    out = margin < -ARENA_TOL
    return {"ok": bool(not out.any()), "box_min": lo.tolist(), "box_max": hi.tolist(), "ground": float(lo[2]),
            "worst_margin": float(margin[k, i]), "worst_time": float(flight.schedule.t[k] - flight.schedule.t_start),
            "worst_agent": names[i], "rows_out": int(out.any(axis=1).sum()), "tolerance": ARENA_TOL,
            "definition": "the physical sphere inside the box of the reference's positions grown by R_S (x, y, top), "
                          "and the centre at or above the ground (m); a row more than the tolerance out is out"}


def plan_margins(flown: Trajectory, scenario: Scenario, t_start: float) -> dict:
    """The flown record against the *plan's* limits: its margin over R_S (obstacles), 2 R_S
    (pairs), v_max and a_max (per axis), each the audit's worst margin (negative = the
    flight went beyond the plan's limit by that much), with when (plan clock) and who."""
    from safeform.analysis.audit import audit_trajectory

    rep = audit_trajectory(flown, scenario)
    out = {}
    for name, what in (("obstacle_clearance", "distance to the obstacle surface - R_S, m"),
                       ("pair_separation", "pair distance - 2 R_S, m"),
                       ("velocity", "v_max - |v| per axis, m/s"),
                       ("acceleration", "a_max - |dv/dt| per axis, m/s^2")):
        c = rep.constraint(name)
        wm = c.worst_margin if math.isfinite(c.worst_margin) else None
        out[name] = {"margin": wm, "excess": None if wm is None else max(0.0, -wm),
                     "time": None if c.worst_time is None else c.worst_time - t_start,
                     "agents": list(c.worst_agents), "obstacle": c.worst_obstacle, "limit": c.limit,
                     "definition": what}
    return out
