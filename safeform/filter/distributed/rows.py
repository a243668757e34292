"""The rows of one agent's local QP, from its own state and the messages it holds.

Everything here is a function of one agent's *local view* (:class:`LocalView`): its own
position and previous velocity now, its own recorded state at the stamp of each message,
and the messages themselves (a neighbour's position and velocity at that stamp). Nothing
reads another agent's present state. The functions are written over a batch of views (one
row per (agent, neighbour) half) only for speed: row r uses the data of half r alone.

Pair rows (README, "The distributed filter"). Both agents i and j of a pair hold the same
stamped states (p, v)_i(s), (p, v)_j(s), age a = k - s steps. From them both compute the
same *pair frame*: the dead-reckoned offset d^ = p_i(s) - p_j(s) + a dt (v_i(s) - v_j(s)),
its unit normal n (from j to i), the mean velocity vbar = (v_i(s) + v_j(s)) / 2 and the
plane point pi_k = (p_i(s) + p_j(s)) / 2 + a dt vbar, which moves with vbar. Agent i keeps
its own side of the plane (its half of the separation), sigma = +1 for i, -1 for j::

    g_i(k+1) = sigma n . (p_i(k) + dt v_i - pi_{k+1}) - R_S >= 0
    <=>  sigma n . v_i >= sigma n . vbar - g_i(k) / dt                        (hard)

and its own half of the range, the ball of radius R_C / 2 about the moving plane point::

    || p_i(k) + dt v_i - pi_{k+1} ||^2 <= (R_C / 2)^2                           (hard)

linearised exactly with the acceleration box (see :func:`range_rows`). Because
g_i + g_j = n . d(k+1) - 2 R_S <= ||d(k+1)|| - 2 R_S and ||d|| <= ||x_i|| + ||x_j||, the
two halves together keep the pair, whatever the delay. The soft rows add the CBF rate,
braking and a cushion mu(a) that grows with the message's age.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from safeform.barriers import braking_speed


@dataclass(frozen=True)
class LocalView:
    """What agents know at one step, as a batch of (agent, neighbour) halves.

    Own state (per agent, (n, 3)): ``p`` position now (m), ``v`` velocity applied in the
    previous step (m/s). Per half h (H halves): ``agent[h]`` the agent that holds it,
    ``other[h]`` the neighbour, ``sigma[h]`` +1 if agent < other else -1, ``age[h]`` steps
    since the stamp, ``own_p``/``own_v`` (H, 3) the agent's own recorded state at the
    stamp, ``msg_p``/``msg_v`` (H, 3) the neighbour's message (its state at the stamp),
    ``ranged[h]`` whether the pair must stay within R_C.
    """

    p: np.ndarray
    v: np.ndarray
    agent: np.ndarray
    other: np.ndarray
    sigma: np.ndarray
    age: np.ndarray
    own_p: np.ndarray
    own_v: np.ndarray
    msg_p: np.ndarray
    msg_v: np.ndarray
    ranged: np.ndarray


@dataclass(frozen=True)
class HalfRows:
    """Rows G v_i >= b (m/s) for the agents ``agent`` (m,): soft and hard bounds."""

    agent: np.ndarray
    G: np.ndarray
    b_soft: np.ndarray
    b_hard: np.ndarray
    kind: np.ndarray  # 0 separation, 1 range, 2 range braking (soft only), 3 obstacle


SEPARATION, RANGE, RANGE_BRAKE, OBSTACLE = range(4)


def cushion(age: np.ndarray, a_max: np.ndarray, dt: float) -> np.ndarray:
    """Feasibility cushion mu(a) (m) of a row built from a stamp ``age`` steps old.

    When a fresher stamp arrives the pair frame moves: the dead-reckoned plane point and
    normal differ from the old ones by at most ~3 ||a_max|| ((a + 1) dt)^2 (each velocity
    changed by at most a_max per axis and second since the stamp). The soft rows keep
    each agent that far inside its half, so that the next frame still holds it. The
    hard rows, which carry the guarantee, have no cushion.
    """
    return 3.0 * float(np.linalg.norm(a_max)) * ((np.asarray(age, float) + 1.0) * dt) ** 2


def pair_frame(view: LocalView, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per half: the unit normal sigma n (H, 3) pointing to the agent's own side, the plane
    point now pi_k (H, 3) and the frame velocity vbar (H, 3). Built from the stamped states
    only, so the two halves of a pair get the same plane (normals opposite)."""
    a = view.age.astype(float)[:, None] * dt
    # the pair's offset from the lower index to the higher, the same numbers on both sides
    lo_p = np.where(view.sigma[:, None] > 0, view.own_p, view.msg_p)
    hi_p = np.where(view.sigma[:, None] > 0, view.msg_p, view.own_p)
    lo_v = np.where(view.sigma[:, None] > 0, view.own_v, view.msg_v)
    hi_v = np.where(view.sigma[:, None] > 0, view.msg_v, view.own_v)
    d = (lo_p - hi_p) + a * (lo_v - hi_v)
    dist = np.sqrt(np.einsum("hc,hc->h", d, d))
    n = d / np.maximum(dist, 1e-12)[:, None]
    n[dist <= 1e-12] = (0.0, 0.0, 1.0)  # coincident: any common normal keeps the argument
    vbar = 0.5 * (lo_v + hi_v)
    pi = 0.5 * (lo_p + hi_p) + a * vbar
    return view.sigma[:, None] * n, pi, vbar


def separation_rows(view: LocalView, R_S: float, a_max: np.ndarray, braking_fraction: float, kappa: float,
                    dt: float) -> HalfRows:
    """One separation row per half: the agent stays on its side of the moving pair plane.

    Hard: n.v_i >= n.vbar - g / dt (g the agent's distance to the plane, less R_S).
    Soft: also the discrete CBF n.(v_i - vbar) >= -kappa g_mu / dt and braking towards the
    plane, n.(v_i - vbar) >= -braking_speed(g_mu) at half the centralised deceleration,
    with g_mu = g - mu(age) floored at 0.
    """
    n, pi, vbar = pair_frame(view, dt)
    me = view.agent
    g = np.einsum("hc,hc->h", n, view.p[me] - pi) - R_S
    nv = np.einsum("hc,hc->h", n, vbar)
    g_mu = np.maximum(g - cushion(view.age, a_max, dt), 0.0)
    # half the centralised braking deceleration: the plane's frame velocity vbar changes
    # when the neighbour changes its velocity (by up to a_max / 2), and the agent must
    # still brake relative to it inside its own box
    a_n = 0.5 * braking_fraction * np.abs(n) @ a_max
    hard = nv - g / dt
    soft = np.maximum.reduce([hard, nv - kappa * g_mu / dt, nv - braking_speed(g_mu, a_n, dt)])
    return HalfRows(me, n, soft, hard, np.full(len(me), SEPARATION, np.int8))


def range_rows(view: LocalView, R_C: float, a_max: np.ndarray, a_brake: float, kappa: float, dt: float) -> HalfRows:
    """Range rows of the ranged halves: the agent stays within R_C / 2 of the moving plane point.

    With x0 = p_i - pi_k, the position the agent reaches at its previous velocity
    x1 = x0 + dt (v_prev - vbar) and e = dt (v_i - v_prev), ||e|| <= eps = ||a_max|| dt^2 in
    the acceleration box, ||x1 + e||^2 <= ||x1||^2 + 2 x1.e + eps^2. So the linear row
    -2 dt x1 . v_i >= ||x1||^2 + eps^2 - T - 2 dt x1 . v_prev keeps ||x(k+1)||^2 <= T.
    Hard: T = (R_C / 2)^2. Soft: T = min(hard, ||x0||^2 + kappa (r_mu^2 - ||x0||^2)) with
    r_mu = R_C / 2 - mu(age), and a braking row keeping the stopping point in the frame,
    x0 + 1.5 dt w + w |w| / (2 a_brake) with w = v_i - vbar, within r_mu (linearised at
    the previous w, like the centralised filter's range braking row).
    """
    sel = np.flatnonzero(view.ranged)
    if not len(sel):
        z = np.zeros(0)
        return HalfRows(np.zeros(0, int), np.zeros((0, 3)), z, z, np.zeros(0, np.int8))
    n, pi, vbar = pair_frame(view, dt)
    me = view.agent[sel]
    pi, vbar = pi[sel], vbar[sel]
    vp = view.v[me]
    r = 0.5 * R_C
    r_mu = np.maximum(r - cushion(view.age[sel], a_max, dt), 0.0)
    eps2 = (float(np.linalg.norm(a_max)) * dt * dt) ** 2
    x0 = view.p[me] - pi
    w0 = vp - vbar
    x1 = x0 + dt * w0
    xx0 = np.einsum("hc,hc->h", x0, x0)
    xx1 = np.einsum("hc,hc->h", x1, x1)
    G = -2.0 * dt * x1
    base = xx1 + eps2 - 2.0 * dt * np.einsum("hc,hc->h", x1, vp)
    hard = base - r * r
    soft = np.maximum(hard, base - (xx0 + kappa * (r_mu**2 - xx0)))
    a_brake = 0.5 * a_brake  # relative to the moving frame, as for separation
    # braking: stopping point s(w) = x0 + 1.5 dt w + w |w| / (2 a), grad along w at w0
    speed = np.sqrt(np.einsum("hc,hc->h", w0, w0))
    s = x0 + 1.5 * dt * w0 + w0 * speed[:, None] / (2 * a_brake)
    gs = np.sqrt(np.einsum("hc,hc->h", s, s))
    s_hat = s / np.maximum(gs, 1e-12)[:, None]
    w_hat = w0 / np.maximum(speed, 1e-12)[:, None]
    lead = 1.5 * dt + speed / (2 * a_brake)
    grad = lead[:, None] * s_hat + (np.einsum("hc,hc->h", w0, s_hat) / (2 * a_brake))[:, None] * w_hat
    # gs + grad . (v_i - vbar - w0) <= r_mu  <=>  -grad . v_i >= gs - r_mu - grad . (vbar + w0)
    b_brake = gs - r_mu - np.einsum("hc,hc->h", grad, vbar + w0)
    m = len(sel)
    return HalfRows(np.concatenate([me, me]), np.concatenate([G, -grad]), np.concatenate([soft, b_brake]),
                    np.concatenate([hard, np.full(m, -np.inf)]),
                    np.concatenate([np.full(m, RANGE, np.int8), np.full(m, RANGE_BRAKE, np.int8)]))
