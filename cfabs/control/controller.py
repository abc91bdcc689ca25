"""The concrete controller: abstract policies refined to the network by the interface ``Eq_2555``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DataError, SynthesisError, UsageError
from ..network.lift import AuxSubsystem, lift
from ..network.nonlinear import phi_function
from ..spec import Spec, load_spec
from ..store.policies import PolicySet, read_policies
from .results import SynthesisResult


class Controller:
    """The concrete decentralised controller: abstract policies refined by the interface ``Eq_2555``.

    At each M-step j (concrete time k = jM) the controller observes the concrete state x(jM)
    and returns the stacked inputs ν(jM + M − 1) = K_i (x_i − x̂_i) + ν̂_i with
    ν̂_i = inputs_i[policy_i[j, cell(x̂_i)]]; by ``Asm: 1`` they are applied at time
    jM + M − 1 only (:meth:`schedule` spreads them over the M one-step times).

    The abstract state x̂ runs alongside, as in the proofs: from x(jM), x((j+1)M) and the
    applied inputs the controller recovers the aggregated noise of each auxiliary
    subsystem, ς̃_i = x_i((j+1)M) − f̃_i(x_i(jM), ν_i, w_i(jM)) with w = G_a x (``Lemma1``),
    and sets x̂_i((j+1)M) = Π_x(f̃_i(x̂_i, ν̂_i, ŵ_i) + ς̃_i), ŵ_i = Π_w((G_a x̂)_i)
    (``eq:abs_dyn``). A subsystem whose abstract state leaves its grid is in the sink
    (:attr:`in_sink`; the guarantee no longer applies): its nearest cell is used from then on.

    With an external disturbance d (``disturbance:``, M = 1) the abstraction of the proofs is driven
    by d̂ = Π_d(d) (docs/derivations.md §14): the input ν̂ = π(x̂) never uses d (the policy is robust
    to every d̂), but advancing x̂ does, so the controller needs the disturbance that acted over the
    last step, measured after the fact: ``ctrl(x, d=d_prev)``. It removes E_d d from the recovered
    noise and adds E_d Π_d(d) to x̂. Without a measurement x̂ cannot follow the abstraction the
    guarantee is about, and the call is refused (:class:`UsageError`).

    The returned input is clipped to the spec's input box U_i coordinate-wise (``clip=True``, the default):
    the guarantees of ``cfabs synthesize`` are proved for the unclipped interface, and they carry over
    unchanged when :meth:`clip_check` finds that clipping never acts while the error stays in its
    envelope (docs/controller.md, "Clipping"); otherwise a clipped step is not covered, and
    :attr:`clip_events` counts the M-steps at which clipping changed an input.

    Parameters
    ----------
    spec : Spec or path
    policies : SynthesisResult, path of a policies directory, or PolicySet
        A directory is checked against ``spec`` by hash.
    clip : bool
        Clip ν to U_i (default). ``False`` returns K_i (x_i − x̂_i) + ν̂_i as is, which may leave U_i.
        Subsystems with an input map (``input_map:``) are never clipped: ν = h(u) lives in the image of
        h, and U_i is the box of u (:attr:`input_bounds` is ±inf there).

    Attributes
    ----------
    input_bounds : ndarray, shape (Σ m_i, 2)
        The box ν is clipped to (stacked U_i; ±inf where nothing is clipped).
    clip_events : int
        M-steps since :meth:`reset` at which clipping changed some coordinate of ν.
    clip_counts : ndarray of int, shape (N,)
        The same per subsystem.

    Examples
    --------
    >>> ctrl = Controller(spec, "policies/")          # doctest: +SKIP
    >>> ctrl.reset(x0)
    >>> nu = ctrl(x0)                                   # ν(M − 1)
    >>> nu = ctrl(x_M)                                  # ν(2M − 1), after observing x(M)
    >>> nu = ctrl(x_2, d=d_1)                           # with a disturbance: d(1), measured at time 2
    >>> ctrl.clip_events                                # M-steps at which clipping acted
    0
    """

    def __init__(self, spec: Spec | str | Path, policies: SynthesisResult | PolicySet | str | Path, *,
                 clip: bool = True):
        self.spec = spec if isinstance(spec, Spec) else load_spec(spec)
        self.clip = bool(clip)
        self.lifted = lift(self.spec)
        if isinstance(policies, SynthesisResult):
            if policies.spec.text_hash != self.spec.text_hash:
                raise DataError("the synthesis result belongs to another spec", "policies")
            pol = {n: policies.group_of(n).policy for n in policies.subsystems}
            inp = {n: policies.group_of(n).inputs for n in policies.subsystems}
            T = policies.horizon
        else:
            ps = policies if isinstance(policies, PolicySet) else read_policies(policies, self.spec)
            pol, inp, T = ps.policy, ps.inputs, ps.horizon
        self.horizon = int(T)
        self.M = int(self.lifted.M)
        subs = self.lifted.subsystems
        for a in subs:
            if a.name not in pol:
                raise DataError(f"no policy for subsystem {a.name!r}", "policies")
            p = pol[a.name]
            if p.ndim != 2 or p.shape[1] != a.state_grid.size or p.shape[0] < self.horizon:
                raise DataError(f"{a.name}: policy of shape {p.shape} does not fit the spec "
                                          f"({self.horizon}, {a.state_grid.size})", "policies")
            arr = np.asarray(inp[a.name], dtype=float)
            if arr.size != arr.shape[0] * a.m:
                raise DataError(f"{a.name}: inputs of shape {inp[a.name].shape}, the spec has m = {a.m}", "policies")
        self._policy = [np.asarray(pol[a.name]) for a in subs]
        self._inputs = [np.asarray(inp[a.name], dtype=float).reshape(len(inp[a.name]), a.m) for a in subs]
        self._xo = self.lifted.state_offsets
        mo = np.concatenate([[0], np.cumsum([a.m for a in subs])]).astype(int)
        self._mo = mo
        self._wo = self.lifted.internal_offsets
        self._Ga = np.asarray(self.lifted.G_aux, dtype=float)
        qs = [0 if a.disturbance_gain is None else a.disturbance_gain.shape[1] for a in subs]
        self._do = np.concatenate([[0], np.cumsum(qs)]).astype(int)  # offsets of each subsystem's d in the stacked d
        self.input_bounds = _input_bounds(subs, int(mo[-1]))
        self.reset()

    # -- stateless pieces
    def cells(self, x_hat: np.ndarray) -> np.ndarray:
        """Cell index of each subsystem's part of the stacked abstract state (-1 outside its grid)."""
        x_hat = np.asarray(x_hat, dtype=float)
        return np.array([int(a.state_grid.index_of(x_hat[self._xo[i]:self._xo[i + 1]])[0])
                         for i, a in enumerate(self.lifted.subsystems)])

    def abstract_input(self, x_hat: np.ndarray, step: int) -> np.ndarray:
        """ν̂(jM + M − 1): the stacked synthesized inputs at M-step ``step`` for the abstract state ``x_hat``."""
        j = int(step)
        if not 0 <= j < self.horizon:
            raise SynthesisError(f"M-step {j} is outside the synthesized horizon [0, {self.horizon}); "
                                 "synthesize with a longer --horizon")
        x_hat = np.asarray(x_hat, dtype=float)
        out = np.zeros(self._mo[-1])
        for i, a in enumerate(self.lifted.subsystems):
            if a.m == 0:
                continue
            xi = x_hat[self._xo[i]:self._xo[i + 1]]
            k = int(a.state_grid.index_of(xi)[0])
            if k < 0:
                k = int(a.state_grid.index_of(np.clip(xi, a.state_grid.lo, a.state_grid.hi))[0])
            out[self._mo[i]:self._mo[i + 1]] = self._inputs[i][self._policy[i][j, k]]
        return out

    def input(self, x: np.ndarray, x_hat: np.ndarray, step: int) -> np.ndarray:
        """``Eq_2555``: ν_i(jM + M − 1) = K_i (x_i − x̂_i) + ν̂_i(jM + M − 1), stacked over subsystems, clipped to
        :attr:`input_bounds` when :attr:`clip` is set (stateless: nothing is counted)."""
        nu = self._refine(np.asarray(x, dtype=float), np.asarray(x_hat, dtype=float), self.abstract_input(x_hat, step))
        return self._clip(nu) if self.clip else nu

    def _clip(self, nu: np.ndarray) -> np.ndarray:
        return np.minimum(np.maximum(nu, self.input_bounds[:, 0]), self.input_bounds[:, 1])

    def clip_check(self, *, epsilon: float | None = None, cells: dict[str, np.ndarray] | None = None) -> ClipCheck:
        """Whether clipping can act while the error stays in its bound (docs/controller.md, "Clipping").

        For every subsystem i, M-step j < T and cell c, the unclipped input K_i e + ν̂_i[j, c] lies in U_i
        for every error e with |e_k| ≤ r_i,k (the per-axis envelope, docs/derivations.md §18.3) exactly when
        ν̂_i[j, c] − |K_i| r_i ≥ lo(U_i) and ν̂_i[j, c] + |K_i| r_i ≤ hi(U_i) (|K_i| entrywise); this checks
        that condition.

        Parameters
        ----------
        epsilon : float, optional
            Check against the eq. (3.4) event ‖x − x̂‖ ≤ ε instead: the margin of input l is ε‖(K_i)_l‖₂.
        cells : dict name -> bool array (n_x,), optional
            Check only these cells of a subsystem (default: every cell, which suffices for every objective).
        """
        from ..guarantee.envelope import subsystem_envelopes

        subs = self.lifted.subsystems
        env = None if epsilon is not None else subsystem_envelopes(self.lifted, self.horizon)
        names, margins, free, total, bad_pairs = [], [], [], [], []
        for i, a in enumerate(subs):
            names.append(a.name)
            K = np.asarray(a.K, dtype=float).reshape(a.m, a.n)
            if epsilon is not None:
                margin = float(epsilon) * np.linalg.norm(K, axis=1)
            else:
                assert env is not None
                margin = np.abs(K) @ np.asarray(env.axis[i], dtype=float)
            margins.append(margin)
            mask = np.ones(a.state_grid.size, dtype=bool) if cells is None or a.name not in cells else \
                np.asarray(cells[a.name], dtype=bool).reshape(a.state_grid.size)
            total.append(int(mask.sum()))
            if a.m == 0:
                free.append(int(mask.sum()))
                bad_pairs.append(0)
                continue
            lo, hi = self.input_bounds[self._mo[i]:self._mo[i + 1]].T
            nu_hat = self._inputs[i][self._policy[i][:self.horizon]]  # (T, n_x, m)
            ok = np.all((nu_hat - margin >= lo) & (nu_hat + margin <= hi), axis=2)  # (T, n_x)
            ok |= ~mask[None, :]
            free.append(int(np.sum(np.all(ok, axis=0) & mask)))
            bad_pairs.append(int(np.sum(~ok)))
        return ClipCheck(names=tuple(names), margin=tuple(margins), free_cells=np.array(free), cells=np.array(total),
                         unsafe_pairs=np.array(bad_pairs), bound="epsilon" if epsilon is not None else "envelope",
                         epsilon=epsilon, clipping=self.clip)

    def _refine(self, x: np.ndarray, x_hat: np.ndarray, nu_hat: np.ndarray) -> np.ndarray:
        nu = nu_hat.copy()
        for i, a in enumerate(self.lifted.subsystems):
            if a.m:
                sl = slice(self._xo[i], self._xo[i + 1])
                nu[self._mo[i]:self._mo[i + 1]] += a.K @ (x[sl] - x_hat[sl])
        return nu

    def schedule(self, nu: np.ndarray) -> np.ndarray:
        """The one-step inputs of an M-step, shape (M, Σ m_i): zero except at k = jM + M − 1 (``Asm: 1``)."""
        out = np.zeros((self.M, self._mo[-1]))
        out[-1] = nu
        return out

    # -- the running controller
    def reset(self, x0: np.ndarray | None = None) -> None:
        """Start at M-step 0 with x̂(0) = Π_x(x0) (default: the spec's initial state)."""
        x0 = self.spec.initial_state if x0 is None else np.asarray(x0, dtype=float)
        self.step = 0
        self.x_hat = self._quantize(x0)
        self.in_sink = np.array([self.cells(self.x_hat)[i] < 0 for i in range(len(self.lifted.subsystems))])
        self._last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self.clip_events = 0
        self.clip_counts = np.zeros(len(self.lifted.subsystems), dtype=np.int64)

    def __call__(self, x: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """Observe x(jM) (and, with disturbances, the d(jM − 1) that acted), advance x̂ (j > 0), return ν(jM + M − 1).

        Raises
        ------
        UsageError
            The spec has a disturbance and ``d`` (stacked over subsystems, Σ q_i values) is missing or
            of the wrong size at a step that advances x̂.
        """
        x = np.asarray(x, dtype=float).reshape(-1)
        if self._last is not None:
            self._advance(x, self._disturbance(d))
        nu_hat = self.abstract_input(self.x_hat, self.step)
        nu = self._refine(x, self.x_hat, nu_hat)
        if self.clip:
            clipped = self._clip(nu)
            changed = clipped != nu
            if changed.any():
                self.clip_events += 1
                self.clip_counts += np.array([bool(changed[self._mo[i]:self._mo[i + 1]].any())
                                              for i in range(len(self.lifted.subsystems))])
            nu = clipped
        self._last = (x.copy(), nu.copy(), nu_hat)  # the applied input: the recovered noise is the true one
        self.step += 1
        return nu

    def _f(self, a: AuxSubsystem, xi: np.ndarray, nu: np.ndarray, w: np.ndarray) -> np.ndarray:
        y = a.A @ xi + a.D @ w + a.constant
        if a.m:
            y = y + a.B @ nu
        if a.nonlinear is not None:
            nl = a.nonlinear
            y = y + nl.E @ phi_function(nl.phi)(nl.F @ xi)
        return y

    def _disturbance(self, d: np.ndarray | None) -> np.ndarray:
        """The stacked measured disturbance (empty without disturbances); refuses a missing one."""
        q = int(self._do[-1])
        if q == 0:
            return np.zeros(0)
        if d is None:
            raise UsageError(f"the spec has an external disturbance: pass the d that acted over the last step "
                             f"(ctrl(x, d=...), {q} value(s)); x̂ is advanced with Π_d(d) (docs/derivations.md §14)")
        arr = np.asarray(d, dtype=float).reshape(-1)
        if arr.size != q:
            raise UsageError(f"d: expected {q} disturbance value(s) stacked over subsystems, found {arr.size}")
        return arr

    def _advance(self, x_new: np.ndarray, d: np.ndarray) -> None:
        x_old, nu, nu_hat = self._last  # type: ignore[misc]
        w = self._Ga @ x_old
        w_hat_raw = self._Ga @ self.x_hat
        new = np.empty_like(self.x_hat)
        for i, a in enumerate(self.lifted.subsystems):
            xs = slice(self._xo[i], self._xo[i + 1])
            ws = slice(self._wo[i], self._wo[i + 1])
            ms = slice(self._mo[i], self._mo[i + 1])
            noise = x_new[xs] - self._f(a, x_old[xs], nu[ms], w[ws])
            w_hat = self._pi_w(a, w_hat_raw[ws])
            new[xs] = self._f(a, self.x_hat[xs], nu_hat[ms], w_hat) + noise
            if a.disturbance_gain is not None and a.disturbance_grid is not None:  # M = 1: E_d d out, E_d Π_d(d) in
                di = d[self._do[i]:self._do[i + 1]]
                new[xs] += a.disturbance_gain @ (a.disturbance_grid.quantize(di[None, :])[0] - di)
        cells = self.cells(new)
        self.in_sink |= cells < 0
        self.x_hat = self._quantize(new)

    def _quantize(self, x: np.ndarray) -> np.ndarray:
        out = np.empty(self._xo[-1])
        for i, a in enumerate(self.lifted.subsystems):
            sl = slice(self._xo[i], self._xo[i + 1])
            g = a.state_grid
            out[sl] = g.quantize(np.clip(x[sl], g.lo, g.hi))[0]
        return out

    @staticmethod
    def _pi_w(a: AuxSubsystem, w: np.ndarray) -> np.ndarray:
        return a.internal_grid.quantize(w)


def _input_bounds(subs: list[AuxSubsystem], m: int) -> np.ndarray:
    """The stacked input boxes U_i, (Σ m_i, 2); ±inf for a subsystem without one or with an input map."""
    out = np.tile([-np.inf, np.inf], (m, 1))
    o = 0
    for a in subs:
        if a.m and a.input_set is not None and a.input_map is None:
            box = np.asarray(a.input_set, dtype=float).reshape(-1, 2)
            if box.shape[0] == a.m:
                out[o:o + a.m] = box
        o += a.m
    return out


@dataclass(frozen=True)
class ClipCheck:
    """Where clipping to U can act while the error stays in its bound (:meth:`Controller.clip_check`).

    Attributes
    ----------
    names : tuple of str
    margin : tuple of ndarray (m_i,)
        |K_i| r_i (envelope) or ε‖(K_i)_l‖₂ (``bound == "epsilon"``): how far K_i (x_i − x̂_i) can reach.
    free_cells, cells : ndarray of int (N,)
        Cells checked at which no M-step's ν̂ ± margin leaves U_i, and cells checked.
    unsafe_pairs : ndarray of int (N,)
        (M-step, cell) pairs at which ν̂ ± margin leaves U_i.
    bound : {"envelope", "epsilon"}
    clipping : bool
        Whether the controller clips at all.
    """

    names: tuple[str, ...]
    margin: tuple[np.ndarray, ...]
    free_cells: np.ndarray
    cells: np.ndarray
    unsafe_pairs: np.ndarray
    bound: str
    epsilon: float | None
    clipping: bool

    @property
    def clip_free(self) -> bool:
        """True when clipping never acts before the first exit: the guarantee is unchanged by it."""
        return bool(np.all(self.unsafe_pairs == 0))

    @property
    def free_subsystems(self) -> int:
        return int(np.sum(self.unsafe_pairs == 0))

    def statement(self) -> str:
        """One line: what clipping does to the guarantee."""
        N = len(self.names)
        with_inputs = sum(1 for m in self.margin if m.size)
        subs = f"{{}}/{N} subsystems ({with_inputs} with inputs)"
        what = "its error envelope (docs/derivations.md §18.3)" if self.bound == "envelope" else \
            f"‖x − x̂‖ ≤ ε = {self.epsilon:g}"
        if self.clip_free:
            return (f"clipping to U never acts while every error stays in {what}: {subs.format(N)}, "
                    f"{int(self.free_cells.sum())}/{int(self.cells.sum())} cells clip-free; the guarantee is unchanged")
        worst = [n for n, b in zip(self.names, self.unsafe_pairs) if b][:3]
        return (f"clipping to U can act while every error stays in {what}: {subs.format(self.free_subsystems)}, "
                f"{int(self.free_cells.sum())}/{int(self.cells.sum())} cells clip-free (not: {', '.join(worst)}"
                f"{', …' if N - self.free_subsystems > 3 else ''}); the guarantee does not cover a step at which "
                "clipping acts (Controller.clip_events counts them)")

    def to_dict(self) -> dict[str, Any]:
        return {"bound": self.bound, "epsilon": self.epsilon, "clipping": self.clipping, "clip_free": self.clip_free,
                "free_subsystems": self.free_subsystems, "statement": self.statement(),
                "subsystems": {n: {"margin": m.tolist(), "free_cells": int(f), "cells": int(c), "unsafe_pairs": int(b)}
                               for n, m, f, c, b in zip(self.names, self.margin, self.free_cells, self.cells,
                                                        self.unsafe_pairs)}}
