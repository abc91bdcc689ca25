"""Finite-horizon dynamic programming on per-subsystem finite MDPs (the :class:`MDP` protocol).

Every programme consumes an :class:`MDP`: ``shape`` = (n_x, n_w, n_u, n_x + 1), sink
last, ``blocks(max_bytes)`` yielding ``(x_start, x_stop, P[x, w, u, x'])`` and
``q_values(v_ext)``. Sweeps stream over blocks, so an MDP of any size is processed in
bounded memory; lattice MDPs compute ``q_values`` without materialising rows.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from typing import Protocol

import numpy as np

from ..errors import UsageError

#: rows streamed per block: 16 MiB blocks stay in reused, already-mapped memory (the IMPaCT robot's 2.1 GB of dense
#: rows: about 1 s per pass from the page cache, against about 2 s with 64 MiB blocks that fault in fresh pages)
DEFAULT_BLOCK_BYTES = 16 * 2**20

#: an MDP whose dense array is at most this large is held in memory for the whole programme
DEFAULT_CACHE_BYTES = 512 * 2**20


class MDP(Protocol):
    """What every dynamic programme consumes: one subsystem's finite MDP ``P[x, w, u, x']``, sink last.

    ``error_bound`` bounds |stored − eq:trans_prob| per entry; ``truncation`` the mass a
    sparse cutoff moved into the sink per row (0 for exact formats).
    """

    @property
    def shape(self) -> tuple[int, int, int, int]: ...

    @property
    def format(self) -> str: ...

    @property
    def error_bound(self) -> float: ...

    @property
    def truncation(self) -> float: ...

    def blocks(self, max_bytes: int = ...) -> Iterator[tuple[int, int, np.ndarray]]: ...

    def q_values(self, v_ext: np.ndarray, max_bytes: int = ...) -> np.ndarray: ...

    def dense(self) -> np.ndarray: ...


def stream_q_values(abstraction: MDP, v_ext: np.ndarray, max_bytes: int = DEFAULT_BLOCK_BYTES) -> np.ndarray:
    """Q[x, w, u] = Σ_x' P[x, w, u, x'] v_ext[x'], streamed over ``abstraction.blocks`` (memory: one block + Q)."""
    nx, nw, nu, _ = abstraction.shape
    out = np.empty((nx, nw, nu))
    for start, stop, P in abstraction.blocks(max_bytes=max_bytes):
        out[start:stop] = P @ v_ext
    return out


def q_values(abstraction: MDP, v_ext: np.ndarray, max_bytes: int = DEFAULT_BLOCK_BYTES) -> np.ndarray:
    """Q[x, w, u] = Σ_x' P[x, w, u, x'] v_ext[x'] for every state (v_ext includes the sink entry)."""
    return abstraction.q_values(np.asarray(v_ext, dtype=float), max_bytes=max_bytes)


def worst_case_exit(abstraction: MDP, horizon: int, max_bytes: int = DEFAULT_BLOCK_BYTES,
                    progress: Callable[[int], None] | None = None) -> np.ndarray:
    """Probability of reaching the sink within ``horizon`` steps, worst case over inputs.

    Solves ``v_0 = 0``, ``v_{t+1}(x) = max_{w, u} [P(sink | x, w, u) + Σ_x' P(x' | x, w, u) v_t(x')]``
    (convention 8: the maximum over external and internal inputs
    bounds the exit probability of every policy and every behaviour of the
    neighbours).

    Returns
    -------
    ndarray
        v_horizon, one value per abstract state.
    """
    if int(horizon) < 0:
        raise UsageError(f"the horizon must be at least 0, found {horizon}", "horizon")
    nx = abstraction.shape[0]
    v = np.zeros(nx + 1)
    v[nx] = 1.0  # the sink is absorbing and counts as exited
    for t in range(horizon):
        Q = q_values(abstraction, v, max_bytes)
        v[:nx] = np.clip(Q.max(axis=(1, 2)), 0.0, 1.0)
        if progress is not None:
            progress(t + 1)
    return v[:nx].copy()


def robust_q_values(abstraction: MDP, v_ext: np.ndarray, max_bytes: int = DEFAULT_BLOCK_BYTES,
                    w_mask: np.ndarray | None = None) -> np.ndarray:
    """Q_min[x, u] = min_w Σ_x' P[x, w, u, x'] v_ext[x']: internal inputs as an adversary.

    The assume-guarantee step of the paper's decentralised synthesis (section
    "Compositional Controller Synthesis", convention 9), on
    :func:`q_values` (memory O(n_x · n_w · n_u) besides one block).
    ``w_mask`` (bool, n_w) restricts the adversary to some internal inputs (default: all).
    """
    if w_mask is not None and not np.any(w_mask):
        raise UsageError("the adversary has no internal input to choose (empty w_mask)", "w_mask")
    q = q_values(abstraction, v_ext, max_bytes)
    return (q if w_mask is None else q[:, w_mask]).min(axis=1)


class DenseMDP:
    """A dense ``P[x, w, u, x']`` in memory, as an exact :class:`MDP`."""

    format = "dense"
    error_bound = 0.0
    truncation = 0.0

    def __init__(self, P: np.ndarray):
        self.P = P
        nx, nw, nu, nxp = (int(s) for s in P.shape)
        self.shape = (nx, nw, nu, nxp)

    def dense(self) -> np.ndarray:
        """The array itself."""
        return self.P

    def q_values(self, v_ext: np.ndarray, max_bytes: int = DEFAULT_BLOCK_BYTES) -> np.ndarray:
        """Q[x, w, u] = P[x, w, u] · v_ext."""
        return stream_q_values(self, v_ext, max_bytes)

    def blocks(self, max_bytes: int = DEFAULT_BLOCK_BYTES) -> Iterator[tuple[int, int, np.ndarray]]:
        nx = self.shape[0]
        step = max(1, int(max_bytes) // max(1, int(np.prod(self.shape[1:])) * 8))
        for xs in range(0, nx, step):
            xe = min(nx, xs + step)
            yield xs, xe, self.P[xs:xe]


def safety_dp(mdp: MDP, safe_mask: np.ndarray, horizon: int, *, internal_mask: np.ndarray | None = None,
              max_bytes: int = DEFAULT_BLOCK_BYTES, cache_bytes: int = DEFAULT_CACHE_BYTES,
              progress: Callable[[int], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Finite-horizon max-min safety programme on one subsystem MDP (convention 9).

    Parameters
    ----------
    mdp : MDP
        ``P[x, w, u, x']`` with the sink last (absorbing, unsafe).
    safe_mask : ndarray of bool, shape (n_x,)
    horizon : int
        T, in M-steps.
    internal_mask : ndarray of bool, shape (n_w,), optional
        Internal inputs the adversary may choose (default: all of W̃_i's grid).
    max_bytes : int
        Block size when streaming.
    cache_bytes : int
        Hold the dense MDP in memory (one read) when it is at most this large; otherwise every step
        streams the MDP from its backend (disk) block by block. Lattice MDPs always use their own
        ``q_values`` (no row is materialised).
    progress : callable(steps_done), optional

    Returns
    -------
    policy : ndarray of int32, shape (T, n_x)
        ``policy[t, x]`` = index of the maximising input at M-step t (the first maximiser).
    value : ndarray, shape (T + 1, n_x)
        ``value[t, x]`` = worst-case probability of staying safe at steps t..T; ``value[T]`` = 1_S.
    """
    nx, nw, nu, nxp = (int(s) for s in mdp.shape)
    T = int(horizon)
    if T < 1:
        raise UsageError(f"the horizon must be at least 1, found {T}", "horizon")
    safe = np.asarray(safe_mask, dtype=bool).reshape(nx)
    if internal_mask is not None:
        internal_mask = np.asarray(internal_mask, dtype=bool).reshape(nw)
        if not internal_mask.any():
            raise UsageError("the adversary has no internal input to choose (empty internal_mask)")
    src = mdp
    if mdp.format != "lattice" and nx * nw * nu * nxp * 8 <= cache_bytes:
        src = DenseMDP(mdp.dense())
    value = np.empty((T + 1, nx))
    policy = np.empty((T, nx), dtype=np.int32)
    value[T] = safe
    v_ext = np.zeros(nxp)  # the sink (last) keeps value 0
    rows = np.arange(nx)
    for k, t in enumerate(range(T - 1, -1, -1)):
        v_ext[:nx] = value[t + 1]
        Q = robust_q_values(src, v_ext, max_bytes, internal_mask)  # (n_x, n_u): min over internal inputs
        best = np.argmax(Q, axis=1)
        value[t] = np.where(safe, np.clip(Q[rows, best], 0.0, 1.0), 0.0)
        policy[t] = best
        if progress is not None:
            progress(k + 1)
    return policy, value


# ----------------------------------------------------------------------------- objectives on a reducer

#: ``reduce(v_ext, op)`` = op over the adversary's ŵ of Σ_x' P(x' | x̂, ŵ, ν̂) v_ext(x'), shape (n_x, n_u)
Reduce = Callable[[np.ndarray, str], np.ndarray]

#: ties of the ν̂ choice: the first input within this of the best (absorbs rounding between backends)
TIE_TOL = 1e-12


class StreamReducer:
    """The streamed :data:`Reduce` of any :class:`MDP` (rows from ``blocks``/``q_values``; dense in memory when small).

    :meth:`many` reduces several value vectors in one pass over the rows (a programme that runs two
    recursions in lockstep reads a disk-backed MDP once per step, not twice).
    """

    def __init__(self, mdp: MDP, w_mask: np.ndarray | None = None, max_bytes: int = DEFAULT_BLOCK_BYTES,
                 cache_bytes: int = DEFAULT_CACHE_BYTES):
        nx, nw, nu, nxp = (int(s) for s in mdp.shape)
        if w_mask is not None:
            w_mask = np.asarray(w_mask, dtype=bool).reshape(nw)
            if not w_mask.any():
                raise UsageError("the adversary has no internal input to choose (empty w_mask)", "w_mask")
        self.w_mask = w_mask
        self.max_bytes = max_bytes
        self.src: MDP = mdp
        if mdp.format != "lattice" and nx * nw * nu * nxp * 8 <= cache_bytes:
            self.src = DenseMDP(mdp.dense())

    def __call__(self, v_ext: np.ndarray, op: str) -> np.ndarray:
        return self._reduce(q_values(self.src, v_ext, self.max_bytes), op)

    def many(self, V: np.ndarray, ops: Sequence[str]) -> list[np.ndarray]:
        """``[reduce(V[:, i], ops[i]) for i]`` with one pass over the rows (``V``: (n_x + 1, k))."""
        if self.src.format == "lattice":  # the lattice backend's q_values takes one vector
            return [self(V[:, i], op) for i, op in enumerate(ops)]
        nx, nw, nu, _ = self.src.shape
        Q = np.empty((nx, nw, nu, V.shape[1]))
        for start, stop, P in self.src.blocks(max_bytes=self.max_bytes):
            Q[start:stop] = P @ V
        return [self._reduce(Q[..., i], op) for i, op in enumerate(ops)]

    def _reduce(self, q: np.ndarray, op: str) -> np.ndarray:
        q = q if self.w_mask is None else q[:, self.w_mask]
        return q.max(axis=1) if op == "max" else q.min(axis=1)


def stream_reducer(mdp: MDP, w_mask: np.ndarray | None = None, max_bytes: int = DEFAULT_BLOCK_BYTES,
                   cache_bytes: int = DEFAULT_CACHE_BYTES) -> Reduce:
    """The streamed :data:`Reduce` of any :class:`MDP` (a :class:`StreamReducer`)."""
    return StreamReducer(mdp, w_mask, max_bytes, cache_bytes)


def reduce_many(reduce: Reduce, V: np.ndarray, ops: Sequence[str]) -> list[np.ndarray]:
    """``reduce`` of every column of ``V`` (n_x + 1, k): one pass over the rows where the reducer allows it."""
    if isinstance(reduce, StreamReducer):
        return reduce.many(V, ops)
    return [reduce(np.ascontiguousarray(V[:, i]), op) for i, op in enumerate(ops)]


def pick(X: np.ndarray, op: str, tie_tol: float = TIE_TOL) -> np.ndarray:
    """Per row, the first ν̂ within ``tie_tol`` of the best (``op`` "max" or "min")."""
    if op == "max":
        return np.argmax(X >= X.max(axis=1, keepdims=True) - tie_tol, axis=1)
    return np.argmax(X <= X.min(axis=1, keepdims=True) + tie_tol, axis=1)


def closed_loop_exit(reduce: Reduce, nx: int, policy: np.ndarray, horizon: int,
                     keep: np.ndarray | None = None) -> np.ndarray:
    """P(reach the sink [or leave ``keep``] within ``horizon``) under ν̂ = policy[t, x̂], ŵ adversarial (max).

    ``e_T = 1 − 1_K``, ``e_t = 1`` off K, else ``e_t(x) = clip(max_ŵ [P(sink | x, ŵ, π_t(x)) + Σ P e_{t+1}], 0, 1)``;
    K = ``keep`` (default every state: the sink alone). Returns e, shape (T + 1, n_x); e[0] is the exit mass.
    """
    T = int(horizon)
    pol = np.asarray(policy, dtype=np.int64)
    if pol.ndim != 2 or pol.shape[0] < T or pol.shape[1] != nx:
        raise UsageError(f"a policy of shape {pol.shape} does not cover T = {T} steps of {nx} states", "policies")
    K = np.ones(nx, dtype=bool) if keep is None else np.asarray(keep, dtype=bool).reshape(nx)
    e = np.empty((T + 1, nx))
    e[T] = np.where(K, 0.0, 1.0)
    v = np.ones(nx + 1)
    rows = np.arange(nx)
    for t in range(T - 1, -1, -1):
        v[:nx] = e[t + 1]
        X = reduce(v, "max")
        e[t] = np.where(K, np.clip(X[rows, pol[t]], 0.0, 1.0), 1.0)
    return e


def min_exit_dp(reduce: Reduce, nx: int, horizon: int, keep: np.ndarray | None = None,
                progress: Callable[[int], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """min over ν̂, max over ŵ of P(reach the sink [or leave ``keep``] within ``horizon``) (issue 12 part 2).

    As :func:`closed_loop_exit` with ``min_ν̂`` in place of the policy. Returns (policy (T, n_x), value (T + 1, n_x)).
    """
    T = int(horizon)
    if T < 1:
        raise UsageError(f"the horizon must be at least 1, found {T}", "horizon")
    K = np.ones(nx, dtype=bool) if keep is None else np.asarray(keep, dtype=bool).reshape(nx)
    value = np.empty((T + 1, nx))
    policy = np.empty((T, nx), dtype=np.int32)
    value[T] = np.where(K, 0.0, 1.0)
    v = np.ones(nx + 1)
    rows = np.arange(nx)
    for k, t in enumerate(range(T - 1, -1, -1)):
        v[:nx] = value[t + 1]
        X = reduce(v, "max")
        best = pick(X, "min")
        value[t] = np.where(K, np.clip(X[rows, best], 0.0, 1.0), 1.0)
        policy[t] = best
        if progress is not None:
            progress(k + 1)
    return policy, value


def reach_avoid_step(reduce: Reduce, v: np.ndarray, target: np.ndarray,
                     avoid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One Bellman step of reach-avoid: ``1`` on the target, ``0`` on avoid, else max_ν̂ min_ŵ Σ P v (sink 0)."""
    return reach_avoid_steps(reduce, [v], target, avoid)[0]


def reach_avoid_steps(reduce: Reduce, vs: Sequence[np.ndarray], target: np.ndarray,
                      avoid: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """:func:`reach_avoid_step` of each value vector in ``vs``, with one pass over the rows (:func:`reduce_many`)."""
    nx = target.size
    V = np.zeros((nx + 1, len(vs)))
    for i, v in enumerate(vs):
        V[:nx, i] = v
    return [_reach_update(X, target, avoid) for X in reduce_many(reduce, V, ["min"] * len(vs))]


def _reach_update(X: np.ndarray, target: np.ndarray, avoid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The reach-avoid value and maximiser from the min-over-ŵ Q-values ``X`` (n_x, n_u): 1 on R, 0 on avoid."""
    best = pick(X, "max")
    new = np.clip(X[np.arange(target.size), best], 0.0, 1.0)
    return np.where(target, 1.0, np.where(avoid, 0.0, new)), best


def _terminal_update(X: np.ndarray, avoid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The terminal reach-avoid value (t < T) and maximiser from the min-over-ŵ Q-values ``X``: 0 on avoid.

    Unlike :func:`_reach_update` a target cell is not absorbing before T: the event asks for the target at T only.
    """
    best = pick(X, "max")
    new = np.clip(X[np.arange(avoid.size), best], 0.0, 1.0)
    return np.where(avoid, 0.0, new), best


def _reach_sets(target: np.ndarray, avoid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, avoid set outside R) as boolean masks."""
    R = np.asarray(target, dtype=bool)
    return R, np.asarray(avoid, dtype=bool) & ~R


def reach_avoid_dp(reduce: Reduce, target: np.ndarray, avoid: np.ndarray, horizon: int,
                   progress: Callable[[int], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Max-min P(reach ``target`` within ``horizon`` while avoiding ``avoid`` and the sink) (issue 15).

    ``V_T = 1_R``, ``V_t = 1`` on R, ``0`` on the avoid set (outside R), else ``max_ν̂ min_ŵ Σ P V_{t+1}``.
    Returns (policy (T, n_x), value (T + 1, n_x)); the policy at target states is the maximiser as well.
    """
    T = int(horizon)
    if T < 1:
        raise UsageError(f"the horizon must be at least 1, found {T}", "horizon")
    R, Av = _reach_sets(target, avoid)
    nx = R.size
    value = np.empty((T + 1, nx))
    policy = np.empty((T, nx), dtype=np.int32)
    value[T] = R
    for k, t in enumerate(range(T - 1, -1, -1)):
        value[t], policy[t] = reach_avoid_step(reduce, value[t + 1], R, Av)
        if progress is not None:
            progress(k + 1)
    return policy, value


def terminal_reach_avoid_dp(reduce: Reduce, target: np.ndarray, avoid: np.ndarray, horizon: int,
                            progress: Callable[[int], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Max-min P(x̂(T) in ``target`` and x̂(k) outside ``avoid`` and the sink for k < T) (issue 25).

    The exact-time reach-avoid of SReachTools' ``Tube('reach-avoid', ...)`` and ArchCompStochasticModels.jl's
    ``ExactTimeReachAvoidSpecification`` (``docs/derivations.md`` §17, terminal time):
    ``W_T = 1_R``, ``W_t = 0`` on the avoid set and the sink, else ``max_ν̂ min_ŵ Σ_x' P W_{t+1}(x')`` (t < T).
    The target is not absorbing (a run that reaches R before T must still be in R at T) and the avoid set does not
    count at T. Returns (policy (T, n_x), value (T + 1, n_x)); ``value[t]`` ≤ the reach-by-T value of
    :func:`reach_avoid_dp` from step t (by induction: equal at T, 1 ≥ W_t on R, both 0 on the avoid set outside
    R, and the Bellman operator is monotone elsewhere).
    """
    policy, value, _ = reach_avoid_stay_dp(reduce, target, avoid, horizon, progress, terminal=True)
    return policy, value


def reach_avoid_inf(reduce: Reduce, target: np.ndarray, avoid: np.ndarray, tol: float, max_iter: int = 10_000,
                    progress: Callable[[int], None] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Infinite-horizon reach-avoid by interval iteration: lower L_k = B^k(1_R), upper U_k = B^k(1_{¬avoid}).

    B is monotone and the value V* (sup over policies, inf over the adversary, of P(reach R before the avoid set
    and the sink, ever)) is its least fixed point, so L_k ≤ V* ≤ U_k for every k (L_k is the k-step value,
    U_0 ≥ V*). Stops at the first k with max(U_k − L_k) ≤ ``tol`` (or at ``max_iter``: the gap is then reported).
    The k-step policy attains L_k over k steps, hence at least L_k over the infinite horizon.

    Returns
    -------
    policy : ndarray (k, n_x), the k-step policy (``policy[t]`` at step t)
    lower : ndarray (k + 1, n_x), ``lower[t]`` = its value from step t (``lower[0]`` = L_k)
    upper : ndarray (n_x,), U_k
    """
    if not (tol > 0 and math.isfinite(tol)):
        raise UsageError(f"the tolerance must be positive and finite, found {tol}", "tolerance")
    R, Av = _reach_sets(target, avoid)
    lows = [R.astype(float)]
    pols: list[np.ndarray] = []
    up = np.where(Av, 0.0, 1.0)
    for k in range(int(max_iter)):
        if float(np.max(up - lows[-1])) <= tol:
            break
        (low, best), (up, _) = reach_avoid_steps(reduce, [lows[-1], up], R, Av)
        lows.append(low)
        pols.append(best.astype(np.int32))
        if progress is not None:
            progress(k + 1)
    if not pols:
        raise UsageError("the reach-avoid value is decided without a step (every state is in the target or the "
                         "avoid set); nothing to synthesise", "reach")
    return np.array(pols[::-1]), np.array(lows[::-1]), up


def reach_avoid_stay_dp(reduce: Reduce, target: np.ndarray, avoid: np.ndarray, horizon: int,
                        progress: Callable[[int], None] | None = None, *,
                        terminal: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`reach_avoid_dp` (``terminal``: :func:`terminal_reach_avoid_dp`) and :func:`min_exit_dp` (no keep
    set) in lockstep: one pass over the rows per step.

    Returns (reach-avoid policy (T, n_x), its value (T + 1, n_x), min-exit policy (T, n_x)); the same
    recursions as the two programmes run one after the other.
    """
    T = int(horizon)
    if T < 1:
        raise UsageError(f"the horizon must be at least 1, found {T}", "horizon")
    R, Av = _reach_sets(target, avoid)
    if terminal:  # before T only the avoid set decides (value 0), the target included
        Av = np.asarray(avoid, dtype=bool)
    nx = R.size
    value = np.empty((T + 1, nx))
    policy = np.empty((T, nx), dtype=np.int32)
    exit_policy = np.empty((T, nx), dtype=np.int32)
    value[T] = R
    e = np.zeros(nx)
    V = np.zeros((nx + 1, 2))
    V[nx, 1] = 1.0  # the sink: value 0 for reach-avoid, exited for min-exit
    rows = np.arange(nx)
    for k, t in enumerate(range(T - 1, -1, -1)):
        V[:nx, 0], V[:nx, 1] = value[t + 1], e
        Xr, Xe = reduce_many(reduce, V, ("min", "max"))
        value[t], policy[t] = _terminal_update(Xr, Av) if terminal else _reach_update(Xr, R, Av)
        exit_policy[t] = pick(Xe, "min")
        e = np.clip(Xe[rows, exit_policy[t]], 0.0, 1.0)
        if progress is not None:
            progress(k + 1)
    return policy, value, exit_policy
