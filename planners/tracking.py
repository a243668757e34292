"""Tracking a planned trajectory with delayed positions (for ``planners.optimal``).

The law, per agent and axis, at step k (t = k dt):

    p_hat = p(t - tau) + dt * (u_{k-D} + ... + u_{k-1})         prediction, D = tau / dt
    e     = p_ref(t) - p_hat
    u_k   = v_ff(t) + sign(e) min(k_p |e|, sqrt(2 a_fb |e|))     feed-forward + feedback (T1)
    u_k   <- clip(u_k, u_{k-1} - a_max dt, u_{k-1} + a_max dt)   acceleration box
    u_k   <- clip(u_k, -v_max, v_max)                            velocity box

with v_ff(t) = (p_ref(t + dt) - p_ref(t)) / dt, the step-average velocity that flies the
plan exactly on the sampled plant p_{k+1} = p_k + dt u_k.

(T1), a departure from the plain linear law: the feedback is capped, per axis, by the
braking curve sqrt(2 a_fb |e|), a_fb = ``feedback_brake`` a_max (the finite-time law of
a double integrator with acceleration a_fb): an agent far off its plan (after a push,
or held back by the filter) closes the gap no faster than it can stop at the plan's
point. Uncapped, k_p |e| for e = 2 m asks for 10 m/s, the box gives 3 m/s, and the rate
limit then needs 4.5 m to take it back: the agent overshoots and oscillates about a
goal the plan holds still (measured +-2 m in generated forests). Below
|e| = 2 a_fb / k_p^2 (0.02 m at the defaults) the law is the linear one. It reads only the delayed
positions (``Observation.p_delayed``, tau old) and its own past commands: the
prediction is exact while the safety filter passes the commands unchanged, because
the plant integrates exactly those commands.

Delay bound (uncompensated law, its linear part): for v = v_ref + k_p (p_ref - p(t - tau)) the error
e = p_ref - p obeys e'(t) = -k_p e(t - tau), stable iff k_p tau < pi / 2 (the
characteristic equation s + k_p e^{-s tau} = 0 has its first root on the imaginary
axis at s = i k_p with k_p tau = pi / 2). :func:`delay_bound` returns that tau.
"""

from __future__ import annotations

import math

import numpy as np


def delay_bound(params) -> float:
    """Largest delay tau (s) for which the uncompensated tracking loop
    e'(t) = -k_p e(t - tau) is asymptotically stable: pi / (2 k_p) (inf for k_p = 0).

    ``params``: anything with ``k_p`` (1/s), e.g. ``OptimalParams``, or a number (k_p).
    """
    k_p = float(getattr(params, "k_p", params))
    return math.inf if k_p <= 0 else math.pi / (2.0 * k_p)


class TrackingLaw:
    """The delay-compensated tracking law (module docstring) for n agents.

    Args:
        v_max, a_max: per-axis limits (3,), m/s, m/s^2.
        dt: control period, s. D: delay in steps (tau = D dt). k_p: position gain, 1/s.
        n: agents.
        feedback_brake: a_fb / a_max of the feedback's braking-curve cap (T1), > 0
            (a large value gives back the linear law).
    """

    def __init__(self, v_max, a_max, dt: float, D: int, k_p: float, n: int, feedback_brake: float = 0.5):
        self.v_max = np.asarray(v_max, float)
        self.a_fb = float(feedback_brake) * np.asarray(a_max, float)
        self.dv = np.asarray(a_max, float) * dt
        self.dt, self.D, self.k_p, self.n = float(dt), int(D), float(k_p), int(n)
        self._hist = np.zeros((max(self.D, 1), n, 3))  # the last D commands, ring
        self._k = 0
        self._prev = np.zeros((n, 3))

    def predict(self, p_delayed: np.ndarray) -> np.ndarray:
        """p_hat (n, 3), m: the present predicted from the delayed positions (n, 3) and
        the last D commands."""
        if self.D == 0:
            return np.asarray(p_delayed, float).copy()
        return np.asarray(p_delayed, float) + self.dt * self._hist.sum(axis=0)

    def last_command(self) -> np.ndarray:
        """The previous command (n, 3), m/s (zero before the first)."""
        return self._prev.copy()

    def command(self, plan, t: float, p_delayed: np.ndarray) -> np.ndarray:
        """The command u_k (n, 3), m/s, for time t (s) on ``plan`` (a ``Plan``), and
        record it for the next predictions."""
        p_hat = self.predict(p_delayed)
        P, _ = plan.sample(np.array([t, t + self.dt]))
        e = P[0] - p_hat
        fb = np.sign(e) * np.minimum(self.k_p * np.abs(e), np.sqrt(2.0 * self.a_fb * np.abs(e)))
        u = (P[1] - P[0]) / self.dt + fb
        u = np.clip(u, self._prev - self.dv, self._prev + self.dv)
        u = np.clip(u, -self.v_max, self.v_max)
        self._prev = u
        if self.D:
            self._hist[self._k % self.D] = u
        self._k += 1
        return u.copy()
