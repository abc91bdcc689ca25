"""Finite-horizon dynamic programming on per-subsystem finite MDPs (the :class:`MDP` protocol).

Every programme consumes an :class:`MDP`: ``shape`` = (n_x, n_w, n_u, n_x + 1), sink
last, ``blocks(max_bytes)`` yielding ``(x_start, x_stop, P[x, w, u, x'])`` and
``q_values(v_ext)``. Sweeps stream over blocks, so an MDP of any size is processed in
bounded memory; lattice MDPs compute ``q_values`` without materialising rows.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Protocol

import numpy as np

from .errors import UsageError

DEFAULT_BLOCK_BYTES = 64 * 2**20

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
