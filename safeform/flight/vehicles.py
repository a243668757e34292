"""The airframes ``safeform fly`` can fly: rotorpy's parameter sets and what safeform adds.

Each :class:`Vehicle` names a rotorpy parameter module and adds what rotorpy does not
state: the **physical radius** (the sphere around the centre of mass that holds the
airframe and its propellers, m) and the gains of the tracking controller. The airframe's
limits are derived from rotorpy's parameters (:func:`envelope`).
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, field

import numpy as np

G = 9.81  #: m/s^2, rotorpy's gravity


@dataclass(frozen=True)
class Vehicle:
    """One airframe.

    Attributes:
        name: the ``--vehicle`` name.
        params_module: the rotorpy module whose ``quad_params`` dict is the model.
        rotor_radius: propeller radius, m (rotorpy's ``rotor_radius`` where it gives one).
        kp_pos, kd_pos: position and velocity gains of rotorpy's SE3Control, per axis (1/s^2, 1/s).
        kp_att, kd_att: its attitude gains (1/s^2, 1/s).
        motor_lead: share of the motor time constant the controller leads its rotor-speed
            command by (0: rotorpy's command as is), see ``safeform.flight.fly``.
        source: where the numbers safeform adds come from.
    """

    name: str
    params_module: str
    rotor_radius: float
    kp_pos: tuple[float, float, float]
    kd_pos: tuple[float, float, float]
    kp_att: float
    kd_att: float
    motor_lead: float
    source: str = ""
    extra: dict = field(default_factory=dict)

    def quad_params(self) -> dict:
        """rotorpy's parameter dict for this airframe (imports rotorpy)."""
        return importlib.import_module(self.params_module).quad_params

    def physical_radius(self, params: dict | None = None) -> float:
        """Radius of the sphere around the centre of mass that holds the airframe, m:
        the farthest rotor hub plus the propeller radius."""
        params = self.quad_params() if params is None else params
        arm = max(float(np.linalg.norm(r)) for r in params["rotor_pos"].values())
        return arm + self.rotor_radius


VEHICLES: dict[str, Vehicle] = {
    # rotorpy's Crazyflie 2.x (Forster 2015; motor lag 72 ms, Eschmann et al. 2024). With
    # rotorpy's SE3Control gains (kp_pos 6.5, kd_pos 4, kp_att 310, kd_att 57) the error on
    # eleven_spheres is 0.122 m, predictor and drag feedforward included: the motors lag
    # and the plan switches its acceleration by 2 m/s^2 at once. These stiffer gains need
    # the motor lead (without it they diverge); chosen on that flight (0.026 m; README,
    # "Flying the plan"); tests/test_fly.py flies a short one within 5 cm.
    "crazyflie": Vehicle("crazyflie", "rotorpy.vehicles.crazyflie_params", rotor_radius=0.0225,
                         kp_pos=(40.0, 40.0, 50.0), kd_pos=(12.0, 12.0, 14.0), kp_att=800.0, kd_att=55.0,
                         motor_lead=0.8, source="rotor radius: the Crazyflie 2.x's 45 mm propeller"),
    # rotorpy's AscTec Hummingbird with rotorpy's own SE3Control gains.
    "hummingbird": Vehicle("hummingbird", "rotorpy.vehicles.hummingbird_params", rotor_radius=0.10,
                           kp_pos=(6.5, 6.5, 15.0), kd_pos=(4.0, 4.0, 9.0), kp_att=544.0, kd_att=46.64,
                           motor_lead=0.0, source="rotor radius: rotorpy's rotor_radius"),
}


@dataclass(frozen=True)
class Envelope:
    """What the airframe can do, from its rotorpy parameters (SI units).

    mass (kg); thrust_max, thrust_min (N, all rotors at their speed limits); hover_speed
    (rad/s per rotor); tilt_max (rad): the largest tilt at which full thrust still holds
    altitude, acos(m g / T_max); a_max (3,) m/s^2: the largest acceleration per axis
    (horizontal sqrt(T_max^2 - (m g)^2) / m, vertical max(T_max / m - g, g)); drag_rate
    (1/s): rotor drag at hover rotor speed per unit airspeed, 4 omega_h k_d / m;
    v_top (m/s): the horizontal speed at which that drag takes all of a_max (the model's
    top speed); radius (m): the physical radius.
    """

    mass: float
    thrust_max: float
    thrust_min: float
    hover_speed: float
    tilt_max: float
    a_max: np.ndarray
    drag_rate: float
    v_top: float
    radius: float


def envelope(vehicle: Vehicle, params: dict | None = None) -> Envelope:
    """The airframe's :class:`Envelope` from rotorpy's parameters."""
    q = vehicle.quad_params() if params is None else params
    m, k, nr = float(q["mass"]), float(q["k_eta"]), int(q["num_rotors"])
    t_max = nr * k * float(q["rotor_speed_max"]) ** 2
    t_min = nr * k * float(q["rotor_speed_min"]) ** 2
    hover = math.sqrt(m * G / (nr * k))
    a_h = math.sqrt(max(t_max ** 2 - (m * G) ** 2, 0.0)) / m
    a_z = max(t_max / m - G, G)
    drag = nr * hover * float(q.get("k_d", 0.0)) / m
    v_top = a_h / drag if drag > 0 else math.inf
    return Envelope(mass=m, thrust_max=t_max, thrust_min=t_min, hover_speed=hover,
                    tilt_max=math.acos(min(1.0, m * G / t_max)), a_max=np.array([a_h, a_h, a_z]),
                    drag_rate=drag, v_top=v_top, radius=vehicle.physical_radius(q))
