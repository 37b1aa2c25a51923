"""The NMPTC problem of Section III of the paper, and the solution record.

Problem (single shooting on the inputs only)
--------------------------------------------
Given the current state ``x_0`` and the desired positions ``y_d,k`` for
``k = 0..N`` (``y_ref`` below), find ``u = [u_0 .. u_{N-1}]`` minimizing the cost
of eq. (3)::

    J(u) = 1/2 sum_{k=0}^{N-1} (ytil_k' Q ytil_k + u_k' R u_k) + 1/2 ytil_N' P ytil_N,
    ytil_k = y_d,k - [x_k, y_k],

where the states follow the Euler design model of eq. (2) without noise,
``x_{k+1} = f_d(x_k, u_k)`` (``sitl_formation.plant.model.f_d``), so that ``J`` is a
function of ``u`` alone. ``Q, R, P`` are diagonal (``q, r, p``); ``P`` is the
paper's ``P_0`` of eq. (3).

Constraints
    * the input box of eq. (4), ``|u_k,j| <= u_max_j``;
    * the paper's "state saturation" of the speed, ``v_min <= V_k <= v_max`` for
      ``k = 1..N``, as a soft quadratic penalty added to the objective::

          pen(u) = 1/2 v_penalty sum_{k=1}^{N} (max(0, V_k - v_max)^2 + max(0, v_min - V_k)^2)

      (``V_k = V_0 + Ts sum_{i<k} u1_i`` is linear in ``u``.)
    * separation from other vehicles (only when ``solve`` is given
      ``others``, the predicted positions ``o_k,j`` (N+1, M, 2) of M other
      vehicles), a soft penalty for k = 1..N::

          sep(u) = 1/2 sep_weight sum_{k=1}^{N} sum_j max(0, d_safe - ||p_k - o_k,j||)^2,
          d_safe = sep_margin * sep_min_m,      p_k = [x_k, y_k],

      The documented minimum distance is ``sep_min_m`` (d_min, default 15 m);
      the penalty acts on ``d_safe`` = 1.5 d_min by default, so the controller
      starts to push away before d_min is reached and the unavoidable
      penetration of a soft penalty is spent in the margin: with the default
      weight 100 the predicted distance stays >= 0.9 d_min in the tests (head-on
      crossing of another vehicle's path). It is not a hard guarantee: a
      tracking error large enough (e.g. two slots less than d_min apart) buys
      its way in, the penalty gradient ``sep_weight * (d_safe - d)`` per stage
      against the tracking weights. A row of ``others`` with a NaN (no
      prediction of vehicle j at step k) is skipped; ``others[0]`` is not
      used (``p_0`` is given). ``sep_weight = 0`` switches the term off.
      The term is not convex (pass left or right): the solvers find a local
      minimum, the side depending on the start. An exactly symmetric
      head-on (the other vehicle's predictions exactly on a straight
      predicted path, nothing else breaking the symmetry) is a saddle: the
      gradient has no lateral part, and the wingman holds back at about
      d_safe instead of passing (safe, but it does not join); half a metre
      of asymmetry is enough to pass.

Both solvers minimize the same ``J + pen (+ sep)`` over the box: ``"newton"``
treats the box exactly (projection), ``"costate"`` with the KKT penalty of
eq. (5)-(6) and a final projection of its answer into the box.
``Solution.cost`` is always ``J`` of eq. (3) alone (the tracking cost);
``Solution.objective`` adds the speed penalty, the separation penalty (with
``others``) and, for ``"costate"``, the KKT penalty with its final weights.

It imports its kernels' layout, :mod:`sitl_formation.state`, :mod:`sitl_formation.names` and
:mod:`sitl_formation.control.defaults`: no estimation, guidance, transport or I/O.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, fields

import numpy as np

from sitl_formation.control import _kernels as kn
from sitl_formation.control import defaults as D
from sitl_formation.names import SOLVERS
from sitl_formation.state import FloatArray


def _pair(name: str, value: object) -> tuple[float, float]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
        raise ValueError(f"NMPTCProblem.{name}: must be a pair of numbers, got {value!r}")
    seq = tuple(value)
    if len(seq) != 2:
        raise ValueError(f"NMPTCProblem.{name}: must be a pair of numbers, got {value!r}")
    out: list[float] = []
    for v in seq:
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise ValueError(f"NMPTCProblem.{name}: must be a pair of numbers, got {value!r}")
        fv = float(v)
        if not math.isfinite(fv):
            raise ValueError(f"NMPTCProblem.{name}: must be finite, got {value!r}")
        out.append(fv)
    return out[0], out[1]


def _number(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"NMPTCProblem.{name}: must be a number, got {value!r}")
    fv = float(value)
    if not math.isfinite(fv):
        raise ValueError(f"NMPTCProblem.{name}: must be finite, got {value!r}")
    return fv


def _integer(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"NMPTCProblem.{name}: must be an integer, got {value!r}")
    iv = int(value)
    if iv < minimum:
        raise ValueError(f"NMPTCProblem.{name}: must be >= {minimum}, got {iv}")
    return iv


@dataclass(frozen=True)
class NMPTCProblem:
    """Data of the NMPTC problem (see the module docstring); validated on creation.

    Solver settings:

    ``newton`` (projected Newton, Bertsekas 1982)
        ``tol``: stop when ``||u - P(u - g)||_inf <= tol`` (``g`` the gradient of
        ``J + pen``, ``P`` the projection on the box); ``max_iter``: iteration cap;
        ``active_eps``: ``eps0`` of the epsilon-active set.
    ``costate`` (the paper's gradient method with the KKT penalty of eq. (5)-(6))
        ``costate_epsilon``: stop the gradient iterations when the cost decrease of one
        iteration is below ``costate_epsilon * max(|J_a|, 1)`` (relative to ``J_a`` when
        ``|J_a| >= 1``, absolute below); ``kkt_mu0``: initial KKT weight
        ``mu_j``; ``kkt_growth``: factor applied to ``mu_j`` while the box is
        still violated by more than ``kkt_tol`` at convergence, up to
        ``kkt_mu_max``; ``costate_max_iter``: cap on the total gradient
        iterations; ``costate_memory``: the Armijo test compares with the
        largest ``J_a`` of the last ``costate_memory`` iterates (the
        nonmonotone line search of Grippo, Lampariello and Lucidi, which lets
        the Barzilai-Borwein steps through; 1 = monotone Armijo). The cost
        variation in the stop test is that of one iteration.

    Separation (used only when ``solve`` gets ``others``; module docstring):
        ``sep_min_m``: the documented minimum distance d_min (m, > 0);
        ``sep_margin``: d_safe = ``sep_margin * sep_min_m`` is where the penalty
        starts (>= 1); ``sep_weight``: its weight (>= 0, 0 = off).
    """

    horizon: int = D.HORIZON
    ts: float = D.TS_S
    q: tuple[float, float] = D.Q
    r: tuple[float, float] = D.R
    p: tuple[float, float] = D.P
    u_max_mps2: tuple[float, float] = D.U_MAX_MPS2
    v_bounds_mps: tuple[float, float] = D.V_BOUNDS_MPS
    solver: str = D.SOLVER
    v_penalty: float = D.V_PENALTY
    # newton
    tol: float = D.TOL
    max_iter: int = D.MAX_ITER
    active_eps: float = 1e-2
    # costate
    costate_epsilon: float = D.COSTATE_EPSILON
    kkt_mu0: float = 1e3
    kkt_growth: float = 10.0
    kkt_mu_max: float = 1e7
    kkt_tol: float = 1e-3
    costate_max_iter: int = D.COSTATE_MAX_ITER
    costate_memory: int = 10
    # separation from other vehicles
    sep_min_m: float = D.SEP_MIN_M
    sep_weight: float = D.SEP_WEIGHT
    sep_margin: float = D.SEP_MARGIN

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "horizon", _integer("horizon", self.horizon, 1))
        ts = _number("ts", self.ts)
        if ts <= 0.0:
            raise ValueError(f"NMPTCProblem.ts: must be > 0, got {ts}")
        s(self, "ts", ts)
        for name in ("q", "p"):
            pair = _pair(name, getattr(self, name))
            if min(pair) < 0.0:
                raise ValueError(f"NMPTCProblem.{name}: weights must be >= 0, got {pair}")
            s(self, name, pair)
        r = _pair("r", self.r)
        if min(r) <= 0.0:
            raise ValueError(f"NMPTCProblem.r: weights must be > 0, got {r}")
        s(self, "r", r)
        u_max_mps2 = _pair("u_max_mps2", self.u_max_mps2)
        if min(u_max_mps2) <= 0.0:
            raise ValueError(f"NMPTCProblem.u_max_mps2: must be > 0, got {u_max_mps2}")
        s(self, "u_max_mps2", u_max_mps2)
        vb = _pair("v_bounds_mps", self.v_bounds_mps)
        if not 0.0 < vb[0] < vb[1]:
            raise ValueError(f"NMPTCProblem.v_bounds_mps: need 0 < v_min < v_max, got {vb}")
        s(self, "v_bounds_mps", vb)
        if self.solver not in SOLVERS:
            raise ValueError(f"NMPTCProblem.solver: must be one of {SOLVERS}, got {self.solver!r}")
        vp = _number("v_penalty", self.v_penalty)
        if vp < 0.0:
            raise ValueError(f"NMPTCProblem.v_penalty: must be >= 0, got {vp}")
        s(self, "v_penalty", vp)
        for name in ("tol", "active_eps", "costate_epsilon", "kkt_mu0", "kkt_tol"):
            v = _number(name, getattr(self, name))
            if v <= 0.0:
                raise ValueError(f"NMPTCProblem.{name}: must be > 0, got {v}")
            s(self, name, v)
        g = _number("kkt_growth", self.kkt_growth)
        if g <= 1.0:
            raise ValueError(f"NMPTCProblem.kkt_growth: must be > 1, got {g}")
        s(self, "kkt_growth", g)
        mm = _number("kkt_mu_max", self.kkt_mu_max)
        if mm < self.kkt_mu0:
            raise ValueError(f"NMPTCProblem.kkt_mu_max: must be >= kkt_mu0, got {mm}")
        s(self, "kkt_mu_max", mm)
        s(self, "max_iter", _integer("max_iter", self.max_iter, 1))
        s(self, "costate_max_iter", _integer("costate_max_iter", self.costate_max_iter, 1))
        s(self, "costate_memory", _integer("costate_memory", self.costate_memory, 1))
        dmin = _number("sep_min_m", self.sep_min_m)
        if dmin <= 0.0:
            raise ValueError(f"NMPTCProblem.sep_min_m: must be > 0, got {dmin}")
        s(self, "sep_min_m", dmin)
        sw = _number("sep_weight", self.sep_weight)
        if sw < 0.0:
            raise ValueError(f"NMPTCProblem.sep_weight: must be >= 0, got {sw}")
        s(self, "sep_weight", sw)
        sm = _number("sep_margin", self.sep_margin)
        if sm < 1.0:
            raise ValueError(f"NMPTCProblem.sep_margin: must be >= 1, got {sm}")
        s(self, "sep_margin", sm)
        # not a dataclass field: dataclasses.asdict/fields/replace see only the settings
        s(self, "_params", self._pack())

    def __reduce__(self) -> tuple[type[NMPTCProblem], tuple[object, ...]]:
        # pickle the settings only; the packed array is rebuilt (and read-only again)
        return (type(self), tuple(getattr(self, f.name) for f in fields(self)))

    def _pack(self) -> FloatArray:
        par = np.zeros(kn.NPAR)
        par[kn.P_TS] = self.ts
        par[kn.P_Q1], par[kn.P_Q2] = self.q
        par[kn.P_R1], par[kn.P_R2] = self.r
        par[kn.P_P1], par[kn.P_P2] = self.p
        par[kn.P_UMAX1], par[kn.P_UMAX2] = self.u_max_mps2
        par[kn.P_VMIN], par[kn.P_VMAX] = self.v_bounds_mps
        par[kn.P_VPEN] = self.v_penalty
        par[kn.P_TOL] = self.tol
        par[kn.P_MAXIT] = self.max_iter
        par[kn.P_EPS0] = self.active_eps
        par[kn.P_EPSILON] = self.costate_epsilon
        par[kn.P_MU0] = self.kkt_mu0
        par[kn.P_GROWTH] = self.kkt_growth
        par[kn.P_MUMAX] = self.kkt_mu_max
        par[kn.P_KKTTOL] = self.kkt_tol
        par[kn.P_CMAXIT] = self.costate_max_iter
        par[kn.P_NMMEM] = self.costate_memory
        par[kn.P_DSAFE] = self.sep_safe_m
        par[kn.P_SEPW] = self.sep_weight
        par.setflags(write=False)
        return par

    @property
    def params(self) -> FloatArray:
        """The problem packed as the flat float64 array the numba kernels take (read-only)."""
        par: FloatArray = self.__dict__["_params"]
        return par

    @property
    def sep_safe_m(self) -> float:
        """d_safe = ``sep_margin * sep_min_m``: the distance below which the separation penalty acts (m)."""
        return self.sep_margin * self.sep_min_m

    @property
    def lower(self) -> FloatArray:
        """Lower bounds of the box of eq. (4), shape (2,)."""
        return -np.asarray(self.u_max_mps2, dtype=np.float64)

    @property
    def upper(self) -> FloatArray:
        """Upper bounds of the box of eq. (4), shape (2,)."""
        return np.asarray(self.u_max_mps2, dtype=np.float64)


@dataclass(frozen=True, eq=False)
class Solution:
    """A solver's answer for one NMPTC problem (arrays are read-only).

    ``u`` (N, 2) inputs; ``x`` (N+1, 4) states predicted by the design model
    under ``u``; ``cost`` J of eq. (3) (tracking only); ``objective`` the
    minimized function: ``J`` + speed-band penalty + separation penalty (with
    ``others``) (+ the KKT penalty of eq. (5) with the final weights for
    ``"costate"``); ``iterations``; ``converged`` whether the
    solver's own stopping rule was met (``"costate"``: and the box is violated
    by at most ``kkt_tol``); ``projected_gradient_inf`` = ``||u - P(u - g)||_inf``
    with ``g`` the gradient of ``J`` + speed (+ separation) penalty (the
    box-KKT residual of the problem, whichever solver); ``box_violation`` =
    ``max(0, max_kj |u_kj| - u_max_j)`` of the returned ``u`` (0 for both
    solvers: ``"costate"`` ends with a projection into the box);
    ``box_violation_raw``: the same before that projection (``"costate"``: the
    penalty method's own violation, at most about ``kkt_tol`` when converged;
    0 for ``"newton"``); ``min_separation_m``: the smallest
    predicted distance ``||p_k - o_k,j||`` over k = 1..N and the rows of
    ``others`` with a prediction (``inf`` without ``others``).
    """

    u: FloatArray
    x: FloatArray
    cost: float
    objective: float
    iterations: int
    converged: bool
    projected_gradient_inf: float
    solver: str = "newton"
    box_violation: float = 0.0
    min_separation_m: float = math.inf
    box_violation_raw: float = 0.0


@dataclass(frozen=True, eq=False)
class SolveInputs:
    """The arguments of one :func:`~sitl_formation.control.solver.solve` call, as the solver saw them, so that
    the call can be replayed (the arrays are not copied: nobody writes to them).

    ``problem`` the problem solved (a wingman on radar solves its radar problem, not the link's); ``x0`` (4,)
    the state estimate; ``y_ref`` (N+1, 2) the desired positions; ``warm`` (N, 2) or None the
    warm start; ``others`` (N+1, M, 2) or None the predicted positions of other vehicles.
    """

    problem: NMPTCProblem
    x0: FloatArray
    y_ref: FloatArray
    warm: FloatArray | None
    others: FloatArray | None
