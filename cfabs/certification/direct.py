"""The joint SDP of :class:`cfabs.certification.sdp._Problem`, assembled once and handed to Clarabel directly.

The SDP of ``cfabs certify`` (the local LMIs ``Eq_888a`` / ``Eq_88a`` or their free-gain Schur form, ``Con_1a``
and the epigraphs of λmax(M̃_i), λmax(X̄_i^{11}) and σmax(C)², objective the branch-2 form of ``Eq_25``) is
affine in its variables x for fixed scalars θ = (κ̂, 1 + π_i, √π_i, c, the objective weights), and every
coefficient is affine in θ: the conic data are

    A(θ) = Σ_j θ_j A_j,   b(θ) = Σ_j θ_j b_j,   q(θ) = Σ_j θ_j q_j   (θ_0 = 1).

cvxpy rebuilds and unpacks that data on every solve (about 5 ms of a 6 ms solve on the 2-D integrator chain,
80 % of the time of ``certify``). :class:`DirectProblem` computes the A_j, b_j, q_j once (dense stacks: row 0 of a
stack is the constant part, row 1 + j the coefficient of x_j) and per solve only forms Σ θ_j A_j over their
common sparsity pattern. Constraints, objective and status rules are those of ``_Problem`` (docs/derivations.md
§5); ``tests/test_certify_speed.py`` compares both on random scalars.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import clarabel
import numpy as np
import scipy.sparse as sp

from ..conditions.lmi import loop_transform
from ..errors import InternalError
from ..network.lift import LiftedNetwork
from ..spec import Certificate
from .decompose import _svec, _svec_index
from .sdp import MARGIN, _Class, _effective_A, _is_normal, class_certificate

#: networks of at most this many states (Σ n_i) use :class:`DirectProblem`; its dense stacks hold
#: (1 + #variables) · n_tot² numbers for Con_1a. Larger ones keep the cvxpy problem (same SDP).
DIRECT_MAX_STATES = 60

#: Clarabel's status → the cvxpy status names that :mod:`cfabs.certification.search` reads (as cvxpy maps them)
STATUS = {"Solved": "optimal", "PrimalInfeasible": "infeasible", "DualInfeasible": "unbounded",
          "AlmostSolved": "optimal_inaccurate", "AlmostPrimalInfeasible": "infeasible_inaccurate",
          "AlmostDualInfeasible": "unbounded_inaccurate", "MaxIterations": "user_limit", "MaxTime": "user_limit"}


@dataclass
class Scalar:
    """A scalar of the SDP (like a cvxpy Parameter, or a solved variable): ``value``."""

    value: Any = None


@dataclass
class _Var:
    """A block of x: offset, shape and kind (``sym``: upper triangle by columns; ``full``: column-major)."""

    offset: int
    shape: tuple[int, int]
    kind: str

    @property
    def size(self) -> int:
        r, c = self.shape
        return r * (r + 1) // 2 if self.kind == "sym" else r * c


@dataclass
class _Expr:
    """A matrix affine in x with coefficients affine in θ: param index → stack (1 + nv, r, c)."""

    parts: dict[int, np.ndarray] = field(default_factory=dict)

    def shape(self) -> tuple[int, int]:
        s = next(iter(self.parts.values())).shape
        return int(s[1]), int(s[2])

    def __add__(self, other: _Expr) -> _Expr:
        out = {k: v.copy() for k, v in self.parts.items()}
        for k, v in other.parts.items():
            out[k] = out[k] + v if k in out else v.copy()
        return _Expr(out)

    def __neg__(self) -> _Expr:
        return _Expr({k: -v for k, v in self.parts.items()})

    def __sub__(self, other: _Expr) -> _Expr:
        return self + (-other)

    def times(self, j: int) -> _Expr:
        """θ_j · self (self must not depend on θ already: the data stay affine in θ)."""
        if set(self.parts) != {0}:
            raise InternalError("direct SDP: a product of two scalars")
        return _Expr({j: self.parts[0]})

    def scaled(self, a: float) -> _Expr:
        return _Expr({k: a * v for k, v in self.parts.items()})

    def lmul(self, L: np.ndarray) -> _Expr:
        return _Expr({k: np.matmul(L, v) for k, v in self.parts.items()})

    def rmul(self, R: np.ndarray) -> _Expr:
        return _Expr({k: np.matmul(v, R) for k, v in self.parts.items()})

    @property
    def T(self) -> _Expr:
        return _Expr({k: np.swapaxes(v, 1, 2) for k, v in self.parts.items()})

    def sym(self) -> _Expr:
        return _Expr({k: 0.5 * (v + np.swapaxes(v, 1, 2)) for k, v in self.parts.items()})


class DirectProblem:
    """The SDP of :class:`cfabs.certification.sdp._Problem` (same constructor and attributes), solved by Clarabel
    from data assembled once (module docstring). ``kappa_hat``, ``one_plus_pi[k]``, ``sqrt_pi[k]``, ``scale``,
    ``psi_weight[k]``, ``r_weight[k]``, ``w_v``, ``beta_weight`` are set through ``.value`` as in ``_Problem``."""

    def __init__(self, net: LiftedNetwork, classes: list[_Class], gains: list[np.ndarray | None], horizon: int,
                 fixed: dict[int, Certificate] | None = None):
        self.net, self.classes, self.gains = net, classes, gains
        self.fixed = fixed or {}
        self._theta: list[Scalar] = [Scalar(1.0)]  # θ_0 = 1: the constants

        def param(value: float) -> Scalar:
            s = Scalar(value)
            self._theta.append(s)
            return s

        self.kappa_hat = param(0.9)
        self.one_plus_pi = [param(2.0) for _ in classes]
        self.sqrt_pi = [param(1.0) for _ in classes]
        self.scale = param(1.0)
        self.psi_weight = [param(1.0) for _ in classes]
        self.r_weight = [param(0.0) for _ in classes]
        self.w_v = param(1.0)
        self.beta_weight = param(0.0)
        self._index = {id(s): j for j, s in enumerate(self._theta)}
        need_beta = any(c.beta > 0 for c in classes)
        G = net.G_aux
        self.reduced = (len(classes) == 1 and classes[0].aux.n == 1 and classes[0].aux.p == 1 and _is_normal(G))
        # the variables, in order
        self._vars: list[dict[str, _Var | None]] = []
        nv = 0

        def var(shape: tuple[int, int], kind: str) -> _Var:
            nonlocal nv
            v = _Var(nv, shape, kind)
            nv += v.size
            return v

        for k, c in enumerate(classes):
            a = c.aux
            if k in self.fixed:
                self._vars.append({})
                continue
            n, p = a.n, a.p
            self._vars.append({"Mt": var((n, n), "sym"), "X11": var((p, p), "sym"), "X12": var((p, n), "full"),
                               "X22": var((n, n), "sym"), "t": var((1, 1), "full"),
                               "tau": var((1, 1), "full") if a.nonlinear is not None else None,
                               "N": var((n, n), "full") if gains[k] is None else None,
                               "r": var((1, 1), "full") if need_beta and c.beta > 0 else None})
        self._s_var = var((1, 1), "full") if need_beta else None
        self.nv = nv
        self.s: Scalar | None = Scalar() if need_beta else None
        self._values: dict[int, dict[str, np.ndarray]] = {}
        self._build(need_beta)

    # -- expressions --------------------------------------------------------

    def _j(self, s: Scalar) -> int:
        return self._index[id(s)]

    def _const(self, M: np.ndarray) -> _Expr:
        M = np.atleast_2d(np.asarray(M, dtype=float))
        st = np.zeros((1 + self.nv, *M.shape))
        st[0] = M
        return _Expr({0: st})

    def _x(self, v: _Var) -> _Expr:
        r, c = v.shape
        st = np.zeros((1 + self.nv, r, c))
        k = 1 + v.offset
        if v.kind == "sym":
            for j in range(r):
                for i in range(j + 1):
                    st[k, i, j] = st[k, j, i] = 1.0
                    k += 1
        else:
            for j in range(c):
                for i in range(r):
                    st[k, i, j] = 1.0
                    k += 1
        return _Expr({0: st})

    def _mat(self, k: int, name: str) -> _Expr:
        """Class k's matrix ``name`` (a variable, or the fixed certificate's constant)."""
        if k in self.fixed:
            val = getattr(self.fixed[k], {"Mt": "Mtilde"}.get(name, name))
            if val is None:
                raise InternalError(f"direct SDP: a fixed certificate without {name}")
            return self._const(np.asarray(val, dtype=float))
        v = self._vars[k][name]
        if v is None:
            raise InternalError(f"direct SDP: class {k} has no variable {name}")
        return self._x(v)

    def _bmat(self, blocks: list[list[_Expr | None]], rows: list[int], cols: list[int]) -> _Expr:
        keys = sorted({j for row in blocks for b in row if b is not None for j in b.parts})
        out = {}
        for j in keys:
            out[j] = np.concatenate([np.concatenate(
                [b.parts[j] if b is not None and j in b.parts else np.zeros((1 + self.nv, r, c))
                 for b, c in zip(row, cols)], axis=2) for row, r in zip(blocks, rows)], axis=1)
        return _Expr(out)

    # -- the SDP ------------------------------------------------------------

    def _build(self, need_beta: bool) -> None:
        zero_rows: list[_Expr] = []  # F = 0
        nonneg: list[_Expr] = []  # F >= 0 entrywise (column vectors)
        soc: list[_Expr] = []  # (F_0, F_1..) with F_0 >= ‖F_1..‖
        psd: list[_Expr] = []  # F ⪰ 0
        obj = self._const(np.zeros((1, 1)))
        for k, c in enumerate(self.classes):
            if k in self.fixed:
                continue
            a, vs = c.aux, self._vars[k]
            n, p = a.n, a.p
            Mt, X11, X12, X22 = (self._mat(k, nm) for nm in ("Mt", "X11", "X12", "X22"))
            t = self._x(_need(vs["t"]))
            for nm in ("t", "tau", "r"):
                if vs[nm] is not None:
                    nonneg.append(self._x(_need(vs[nm])))
            A = _effective_A(a)
            gain = self.gains[k]
            free_gain = gain is None
            Acl = A + a.B @ (np.zeros((a.m, n)) if gain is None else gain)
            D = a.D
            opp, kap = self._j(self.one_plus_pi[k]), self._j(self.kappa_hat)
            if a.nonlinear is None:
                E = None
                q = 0
                rhs = self._bmat([[Mt.times(kap) + X22, X12.T], [X12, X11]], [n, p], [n, p])
            else:
                E, F = a.nonlinear.E, a.nonlinear.F
                q = E.shape[1]
                b_eff = loop_transform(a.A, a.nonlinear)[1]
                two_b = 0.0 if math.isinf(b_eff) else 2.0 / b_eff
                tau = self._x(_need(vs["tau"]))
                one = self._const(np.ones((1, 1)))
                if self.fixed:  # with fixed neighbours the scale is pinned: rescaling by 1/τ would change Con_1a
                    zero_rows.append(tau - one)
                else:
                    nonneg.append(tau - one.scaled(1e-6))
                rhs = self._bmat([[Mt.times(kap) + X22, X12.T, -_scalar_times(tau, F.T)],
                                  [X12, X11, None],
                                  [-_scalar_times(tau, F), None, _scalar_times(tau, two_b * np.eye(q))]],
                                 [n, p, q], [n, p, q])
            H = [Acl, D] + ([E] if E is not None else [])
            dims = [n, p] + ([q] if E is not None else [])
            if free_gain:
                Nv = self._x(_need(vs["N"]))
                big = self._schur(Mt, Nv, D, E, rhs, opp, self._j(self.sqrt_pi[k]))
                psd.append(big - self._const(MARGIN * np.eye(big.shape()[0])))
            else:
                blocks: list[list[_Expr | None]] = []
                for i, Hi in enumerate(H):
                    row: list[_Expr | None] = []
                    for j, Hj in enumerate(H):
                        term = Mt.lmul(Hi.T).rmul(Hj)
                        row.append(term.times(opp) if i == j else term)
                    blocks.append(row)
                lhs = self._bmat(blocks, dims, dims)
                diff = (rhs - lhs).sym()
                psd.append(diff - self._const(MARGIN * np.eye(sum(dims))))
            psd.append(Mt - self._const(np.eye(n)).times(self._j(self.scale)))
            psd.append(_scalar_eye(t, n) - Mt)
            obj = obj + t.times(self._j(self.psi_weight[k]))
            tr = Mt.rmul(c.ee)  # trace(M̃ ee)
            obj = obj + _trace(tr).times(self._j(self.w_v))
            if vs["r"] is not None:
                r = self._x(vs["r"])
                psd.append(_scalar_eye(r, p) - X11)
                obj = obj + r.times(self._j(self.r_weight[k]))
        self._network(need_beta, nonneg, soc, psd)
        if self._s_var is not None:
            s = self._x(self._s_var)
            nonneg.append(s)
            obj = obj + s.times(self._j(self.beta_weight))
        self._assemble(zero_rows, nonneg, soc, psd, obj)

    def _schur(self, Mt: _Expr, Nv: _Expr, D: np.ndarray, E: np.ndarray | None, rhs: _Expr, opp: int,
               sqrt_pi: int) -> _Expr:
        """:func:`cfabs.certification.sdp.schur_local_lmi`: [[R', Wᵀ, √π Vᵀ], [W, M̃, 0], [√π V, 0, M̃]]."""
        n, p = D.shape
        q = 0 if E is None else E.shape[1]
        Hs = [D] + ([E] if E is not None else [])
        dims = [n, p] + ([q] if q else [])
        # π blkdiag(0, DᵀM̃D, EᵀM̃E) = (1 + π) blkdiag(…) − blkdiag(…)
        diag_blocks: list[list[_Expr | None]] = [[None] * len(dims) for _ in dims]
        for i, Hi in enumerate(Hs, start=1):
            diag_blocks[i][i] = Mt.lmul(Hi.T).rmul(Hi)
        diag = self._bmat(diag_blocks, dims, dims)
        Rp = rhs - diag.times(opp) + diag
        d = sum(dims)
        w_row: list[_Expr | None] = [Nv, *(Mt.rmul(Hi) for Hi in Hs)]
        v_row: list[_Expr | None] = [Nv, *([None] * len(Hs))]
        W = self._bmat([w_row], [n], dims)
        V = self._bmat([v_row], [n], dims)
        big = self._bmat([[Rp, W.T, V.T.times(sqrt_pi)], [W, Mt, None], [V.times(sqrt_pi), None, Mt]],
                         [d, n, n], [d, n, n])
        return big.sym()

    def _network(self, need_beta: bool, nonneg: list[_Expr], soc: list[_Expr], psd: list[_Expr]) -> None:
        """``Con_1a`` (per eigenvalue of G_a when reduced) and the σmax(C)² epigraph, as in ``_Problem``."""
        net, classes = self.net, self.classes
        G = np.asarray(net.G_aux, dtype=float)
        if self.reduced:
            lam = np.linalg.eigvals(G)
            pts = np.unique(np.round(np.stack([np.abs(lam) ** 2, lam.real, lam.imag], axis=1), 12), axis=0)
            X11, X12, X22 = (self._mat(0, nm) for nm in ("X11", "X12", "X22"))
            col = np.ones((len(pts), 1))
            # −MARGIN − (x1 |λ|² + 2 x2 Re λ + x3) >= 0
            lin = X11.lmul(pts[:, :1]) + X12.lmul(2.0 * pts[:, 1:2]) + X22.lmul(col)
            nonneg.append(self._const(-MARGIN * col) - lin)
            if need_beta and self._s_var is not None:
                s = self._x(self._s_var)
                one = self._const(np.ones((1, 1)))
                for _, re, im in pts:  # (x1 re + x2)² + (x1 im)² <= s: ‖(2u, 2v, s − 1)‖ <= s + 1
                    u = X11.scaled(float(re)) + X12
                    v = X11.scaled(float(im))
                    soc.append(self._bmat([[s + one], [u.scaled(2.0)], [v.scaled(2.0)], [s - one]],
                                          [1, 1, 1, 1], [1]))
            return
        idx = [0] * net.N
        for k, c in enumerate(classes):
            for i in c.members:
                idx[i] = k
        ps = [net.subsystems[i].p for i in range(net.N)]
        ns = [net.subsystems[i].n for i in range(net.N)]
        X11b = self._bmat([[self._mat(idx[i], "X11") if i == j else None for j in range(net.N)]
                           for i in range(net.N)], ps, ps)
        X12b = self._bmat([[self._mat(idx[i], "X12") if i == j else None for j in range(net.N)]
                           for i in range(net.N)], ps, ns)
        X22b = self._bmat([[self._mat(idx[i], "X22") if i == j else None for j in range(net.N)]
                           for i in range(net.N)], ns, ns)
        S = X11b.lmul(G.T).rmul(G) + X12b.lmul(G.T) + X12b.T.rmul(G) + X22b
        ntot = G.shape[1]
        psd.append(-S.sym() - self._const(MARGIN * np.eye(ntot)))
        if need_beta and self._s_var is not None:
            s = self._x(self._s_var)
            C = X11b.lmul(G.T) + X12b.T
            ptot = G.shape[0]
            psd.append(self._bmat([[_scalar_eye(s, ptot), C.T], [C, self._const(np.eye(ntot))]],
                                  [ptot, ntot], [ptot, ntot]))

    def _assemble(self, zero_rows: list[_Expr], nonneg: list[_Expr], soc: list[_Expr], psd: list[_Expr],
                  obj: _Expr) -> None:
        """Clarabel's A x + s = b, s ∈ K: per θ_j the rows −(linear part), b_j = constant part."""
        P = len(self._theta)
        rows: list[dict[int, np.ndarray]] = []  # per constraint: θ_j → (1 + nv, rows) in the cone's order
        cones: list[Any] = []

        def vec(e: _Expr) -> dict[int, np.ndarray]:  # column vectors (and 1 x 1): their entries
            if e.shape()[1] != 1:
                raise InternalError("direct SDP: a vector constraint that is not a column")
            return {j: st[:, :, 0] for j, st in e.parts.items()}

        for e in zero_rows:
            rows.append(vec(e))
            cones.append(clarabel.ZeroConeT(e.shape()[0] * e.shape()[1]))
        for e in nonneg:
            rows.append(vec(e))
            cones.append(clarabel.NonnegativeConeT(e.shape()[0] * e.shape()[1]))
        for e in soc:
            rows.append(vec(e))
            cones.append(clarabel.SecondOrderConeT(e.shape()[0]))
        for e in psd:
            d = e.shape()[0]
            if d == 1:  # a 1 x 1 LMI is a scalar inequality
                rows.append(vec(e))
                cones.append(clarabel.NonnegativeConeT(1))
            else:
                rows.append({j: _svec(st) for j, st in e.parts.items()})
                cones.append(clarabel.PSDTriangleConeT(d))
        m = sum(next(iter(r.values())).shape[1] for r in rows)
        A_parts = np.zeros((P, m, self.nv))
        b_parts = np.zeros((P, m))
        at = 0
        for r in rows:
            width = next(iter(r.values())).shape[1]
            for j, st in r.items():
                A_parts[j, at:at + width] = -st[1:].T
                b_parts[j, at:at + width] = st[0]
            at += width
        pattern = np.any(A_parts != 0.0, axis=0)
        rr, cc = np.nonzero(pattern.T)  # column-major: CSC order
        self._A_rows, self._A_cols = cc, rr
        self._A_vals = A_parts[:, cc, rr].T  # (nnz, P)
        indptr = np.searchsorted(rr, np.arange(self.nv + 1))
        self._A = sp.csc_matrix((np.ones(len(rr)), cc, indptr), shape=(m, self.nv))
        self._b = b_parts.T  # (m, P)
        q = obj.parts
        self._q = np.zeros((self.nv, P))
        for j, st in q.items():
            self._q[:, j] = st[1:, 0, 0]
        self._cones = cones
        self._P = sp.csc_matrix((self.nv, self.nv))
        self._settings = clarabel.DefaultSettings()  # Clarabel's defaults, as cvxpy calls it
        self._settings.verbose = False
        self.status: str | None = None
        self.value: float | None = None  # the optimal value of the last solve (as cvxpy's problem.value)

    def data(self) -> tuple[sp.csc_matrix, np.ndarray, np.ndarray]:
        """A(θ), b(θ), q(θ) at the current scalars (A shares its pattern with every call; its values are new)."""
        th = np.array([float(s.value) for s in self._theta])
        self._A.data = self._A_vals @ th
        return self._A, self._b @ th, self._q @ th

    def solve(self) -> str:
        """Solve with Clarabel; the status in cvxpy's names (only ``optimal`` is ever used as a certificate)."""
        A, b, q = self.data()
        try:
            sol = clarabel.DefaultSolver(self._P, q, A, b, self._cones, self._settings).solve()
        except (RuntimeError, ValueError):
            self.status = "solver_error"
            return self.status
        self.status = STATUS.get(str(sol.status), "solver_error")
        self._values = {}
        self.value = None
        if self.status in ("optimal", "optimal_inaccurate"):
            x = np.asarray(sol.x, dtype=float)
            self.value = float(q @ x)
            for k, vs in enumerate(self._vars):
                self._values[k] = {nm: _value(x, v) for nm, v in vs.items() if v is not None}
            if self.s is not None and self._s_var is not None:
                self.s.value = float(x[self._s_var.offset])
        elif self.s is not None:
            self.s.value = None
        return self.status

    def certificates(self) -> list[Certificate]:
        """The certificates of the last solve (as ``_Problem.certificates``)."""
        return [self.fixed[k] if k in self.fixed else
                class_certificate(c, self._values[k], self.gains[k], float(self.kappa_hat.value),
                                  float(self.one_plus_pi[k].value) - 1.0)
                for k, c in enumerate(self.classes)]


def _need(v: _Var | None) -> _Var:
    if v is None:
        raise InternalError("direct SDP: a missing variable")
    return v


def _scalar_times(e: _Expr, M: np.ndarray) -> _Expr:
    """e · M for a 1 x 1 expression e and a constant matrix M."""
    return _Expr({j: st * np.asarray(M, dtype=float)[None] for j, st in e.parts.items()})


def _scalar_eye(e: _Expr, n: int) -> _Expr:
    """e · I_n for a 1 x 1 expression e."""
    return _scalar_times(e, np.eye(n))


def _trace(e: _Expr) -> _Expr:
    return _Expr({j: np.trace(st, axis1=1, axis2=2)[:, None, None] for j, st in e.parts.items()})


def _value(x: np.ndarray, v: _Var) -> np.ndarray:
    """Block ``v`` of the solution x as a matrix."""
    r, c = v.shape
    seg = x[v.offset:v.offset + v.size]
    if v.kind == "sym":  # the upper triangle by columns, as _x lays it out
        rows, cols, _ = _svec_index(r)
        out = np.zeros((r, r))
        out[rows.astype(int), cols.astype(int)] = seg  # (float-typed when empty: r = 0)
        out[cols.astype(int), rows.astype(int)] = seg
        return out
    return seg.reshape((r, c), order="F")
