"""A control-barrier-function safety filter on the commanded velocity (a QP through qpsolvers).

Interface
---------
- ``CbfConfig``: alpha (1/s), the solver, the infeasible fallback's weights.
- ``Barrier``: the stacked barriers of one period (rows ``n_k . u >= rhs_k``) from
  ``barriers(own_pos, others_pos, others_vel, safe_distances, alpha)``.
- ``CbfFilter(cfg)``: one agent's filter with its warm start and counters; ``filter(v_nom,
  own_vel, barrier, limits) -> (3,)``; ``ticks``, ``infeasible_ticks``, ``max_violation_mps``.
- ``filter_many(filters, v_nom, own_vel, barrier, bounds, limits) -> (M, 3)``: M agents'
  filters on their rows of one Barrier (the envelopes, ``envelopes(...)``, computed at once;
  the QPs are solved one agent at a time: each is its own small problem with its own warm
  start and infeasibility, which one stacked problem would merge).

The filter: u* = argmin |u - v_nom|^2 subject to, for every neighbour or obstacle k,
h_k = |p_k|^2 - d_k^2 (p_k = own position - theirs, d_k the safe distance) and
dh_k/dt = 2 p_k . (u - v_k) >= -alpha h_k, with the drone's velocity taken to be the command
(single integrator) and theirs held. Each row is divided by 2|p_k|, so it reads in m/s:
n_k . u >= n_k . v_k - alpha h_k / (2 |p_k|), n_k = p_k / |p_k|. Every drone takes the whole
avoidance on itself (it does not count on the other's half), so non-cooperating drones and
moving obstacles are covered too.

Airspeed envelope, linearised about the current velocity's direction e: ASPD_MIN <= e . u
<= ASPD_MAX (a fixed wing cannot slow below ASPD_MIN along its course), plus |u_x|, |u_y|,
|u_z| <= ASPD_MAX, so no answer is far beyond what commands_from_velocity will clamp.

Infeasible (e.g. closing neighbours on both sides, or an obstacle dead ahead closer than the
turn allows): the least-violating answer instead of an exception: slacks s_k >= 0 on the
barrier rows, minimising |s|^2 + eps |u - v_nom|^2 (eps small: the violation first, then the
change) under the same, always satisfiable, envelope. Such periods are counted with the
largest violation (m/s along n_k), for the agent's exit summary.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import pairwise

import numpy as np
from numpy.typing import NDArray

from agent.limits import Limits

FloatArray = NDArray[np.float64]
_COINCIDENT_M = 1e-9
_IDENTITY = np.eye(3)  # the QP's P: |u - v_nom|^2


@dataclass(frozen=True)
class CbfConfig:
    # 1/s: with d = 2 m a pair may close at alpha (r^2 - d^2) / 2r, i.e. 1.5 m/s at the
    # formation's 4 m and 36 m/s (head-on at cruise) from about 72 m.
    alpha_per_s: float = 1.0
    solver: str = "daqp"
    fallback_change_weight: float = 1e-4  # eps: the infeasible answer's pull to v_nom


@dataclass(frozen=True)
class Barrier:
    """Rows n_k . u >= rhs_k, one per neighbour or obstacle, and h_k for the record."""

    normals: FloatArray  # (K, 3)
    rhs_mps: FloatArray  # (K,)
    h_m2: FloatArray  # (K,)


def barriers(own_pos_ned_m: FloatArray, others_pos_ned_m: FloatArray,
             others_vel_ned_mps: FloatArray, safe_distances_m: FloatArray,
             alpha_per_s: float) -> Barrier:
    """The barrier rows for the drone at ``own_pos`` (3,) against K others (module doc); or
    K rows of many drones, ``own_pos`` (K, 3) the drone of each row."""
    p = np.asarray(own_pos_ned_m, dtype=np.float64).reshape(-1, 3) - np.asarray(
        others_pos_ned_m, dtype=np.float64).reshape(-1, 3)
    r = np.sqrt(np.einsum("ki,ki->k", p, p))
    coincident = r < _COINCIDENT_M
    # No direction when coincident: climb, which a fixed wing can always do.
    n = np.where(coincident[:, None], np.array([0.0, 0.0, -1.0]),
                 p / np.where(coincident, 1.0, r)[:, None])
    h = r * r - np.asarray(safe_distances_m, dtype=np.float64) ** 2
    vel = np.asarray(others_vel_ned_mps, dtype=np.float64).reshape(-1, 3)
    rhs = np.einsum("ki,ki->k", n, vel) - alpha_per_s * h / (2.0 * np.maximum(r, 1e-3))
    return Barrier(n, rhs, h)


def envelopes(v_nom_ned_mps: FloatArray, own_vel_ned_mps: FloatArray,
              limits: Limits) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The linearised envelope's rows G u <= h of M agents ((M, 2, 3) and (2,)) and the box
    bound (3,) (module doc): e is the current velocity's direction, the nominal's when still."""
    own = np.asarray(own_vel_ned_mps, dtype=np.float64)
    nom = np.asarray(v_nom_ned_mps, dtype=np.float64)
    n = np.sqrt(np.einsum("ki,ki->k", own, own))
    n_nom = np.maximum(np.sqrt(np.einsum("ki,ki->k", nom, nom)), 1e-9)
    moving = n > 1e-6
    e = np.where(moving[:, None], own / np.where(moving, n, 1.0)[:, None], nom / n_nom[:, None])
    g = np.stack([e, -e], axis=1)
    h = np.array([limits.airspeed_max_mps, -limits.airspeed_min_mps])
    return g, h, np.full(3, limits.airspeed_max_mps)


def filter_many(filters: Sequence[CbfFilter], v_nom_ned_mps: FloatArray,
                own_vel_ned_mps: FloatArray, barrier: Barrier, bounds: NDArray[np.int64],
                limits: Limits) -> FloatArray:
    """Each agent's ``filter`` (agent a: ``filters[a]``, its barrier rows
    ``bounds[a]:bounds[a + 1]``), the envelopes computed once for all: (M, 3)."""
    g_env, h_env, box = envelopes(v_nom_ned_mps, own_vel_ned_mps, limits)
    v_nom = np.asarray(v_nom_ned_mps, dtype=np.float64)
    m = len(filters)
    # Where the nominal velocity satisfies every row it is the QP's answer (its objective
    # is 0 there): no solve. Most periods of a formation in flight are such periods.
    edge_list = np.asarray(bounds).tolist()
    owner = np.repeat(np.arange(m), [hi - lo for lo, hi in pairwise(edge_list)])
    unsafe = np.einsum("ki,ki->k", barrier.normals, v_nom[owner]) < barrier.rhs_mps
    solve = np.bincount(owner[unsafe], minlength=m) > 0
    solve |= (np.einsum("kji,ki->kj", g_env, v_nom) > h_env).any(axis=1)
    solve |= (np.abs(v_nom) > box).any(axis=1)
    out = v_nom.copy()
    for a, f in enumerate(filters):
        if not solve[a]:
            f.accept(out[a])
            continue
        lo, hi = edge_list[a], edge_list[a + 1]
        rows = Barrier(barrier.normals[lo:hi], barrier.rhs_mps[lo:hi], barrier.h_m2[lo:hi])
        out[a] = f.solve(v_nom_ned_mps[a], rows, g_env[a], h_env, box)
    return out


class CbfFilter:
    """One agent's CBF-QP with its warm start and its infeasibility count."""

    def __init__(self, cfg: CbfConfig | None = None) -> None:
        self.cfg = cfg or CbfConfig()
        self.ticks = 0
        self.infeasible_ticks = 0
        self.max_violation_mps = 0.0
        self._warm: FloatArray | None = None

    def filter(self, v_nom_ned_mps: FloatArray, own_vel_ned_mps: FloatArray, barrier: Barrier,
               limits: Limits) -> FloatArray:
        """The safe velocity closest to ``v_nom`` (or the least-violating one, counted)."""
        v_nom = np.asarray(v_nom_ned_mps, dtype=np.float64)
        g_env, h_env, box = envelopes(v_nom[None, :], np.asarray(
            own_vel_ned_mps, dtype=np.float64)[None, :], limits)
        return self.solve(v_nom, barrier, g_env[0], h_env, box)

    def accept(self, v_nom: FloatArray) -> None:
        """A period whose nominal velocity is safe (``filter_many``'s check): it is the answer."""
        self.ticks += 1
        self._warm = np.array(v_nom, dtype=np.float64)

    def solve(self, v_nom: FloatArray, barrier: Barrier, g_env: FloatArray, h_env: FloatArray,
              box: FloatArray) -> FloatArray:
        """``filter`` with the envelope rows given (``envelopes``, for many agents at once)."""
        self.ticks += 1
        # imported here: qpsolvers pulls in scipy.sparse (a second of start-up on a loaded
        # machine), which agents flying other methods need not pay
        from qpsolvers import solve_qp

        k = barrier.rhs_mps.size
        g = np.vstack([-barrier.normals, g_env])
        h = np.concatenate([-barrier.rhs_mps, h_env])
        u = solve_qp(_IDENTITY, -v_nom, g, h, lb=-box, ub=box, solver=self.cfg.solver,
                     initvals=self._warm)
        if u is not None:
            self._warm = np.asarray(u, dtype=np.float64)
            return self._warm.copy()
        return self._least_violating(v_nom, barrier, g_env, h_env, box, k)

    def _least_violating(self, v_nom: FloatArray, barrier: Barrier, g_env: FloatArray,
                         h_env: FloatArray, box: FloatArray, k: int) -> FloatArray:
        from qpsolvers import solve_qp

        eps = self.cfg.fallback_change_weight
        # x = [u (3), s (k)]: -n.u - s <= -rhs, s >= 0, envelope on u only.
        p = np.diag(np.concatenate([np.full(3, eps), np.ones(k)]))
        q = np.concatenate([-eps * v_nom, np.zeros(k)])
        g = np.vstack([np.hstack([-barrier.normals, -np.eye(k)]),
                       np.hstack([g_env, np.zeros((2, k))])])
        h = np.concatenate([-barrier.rhs_mps, h_env])
        lb = np.concatenate([-box, np.zeros(k)])
        ub = np.concatenate([box, np.full(k, np.inf)])
        x = solve_qp(p, q, g, h, lb=lb, ub=ub, solver=self.cfg.solver)
        self.infeasible_ticks += 1
        if x is None:  # cannot happen with a satisfiable envelope; keep flying the nominal
            self._warm = None
            return np.clip(v_nom, -box, box)
        x = np.asarray(x, dtype=np.float64)
        u = x[:3]
        violation = np.maximum(barrier.rhs_mps - barrier.normals @ u, 0.0)
        self.max_violation_mps = max(self.max_violation_mps, float(violation.max(initial=0.0)))
        self._warm = u.copy()
        return u
