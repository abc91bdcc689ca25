"""Export the refined controller for a deployment that has no cfabs: a JSON lookup table or a C header.

Both hold the same data (:func:`controller_table`): every subsystem's state grid (per-axis lower bound, cell width,
count, representative points) with the quantiser written out as a formula, the abstract inputs ν̂ per M-step (one
table when the policy is stationary) and cell, the interface gains K_i, the input boxes U_i that the input is
clipped to, the horizon, the spec's name and SHA-256, the guarantee recorded with the policies, and the data the
abstract state x̂ is advanced with (the lifted matrices, G_a, the internal-input grids). The C header
(:func:`c_header`) implements the same map as :class:`~cfabs.control.controller.Controller`:
``cfabs_cell_index``, ``cfabs_input`` (K(x − x̂) + ν̂, clipped) and the running ``cfabs_reset`` / ``cfabs_step``.
docs/controller.md describes the loop, the clipping and a pure-Python reader of the JSON table.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any, Literal

import numpy as np
import scipy.sparse as sp

from ..errors import UsageError
from ..spec import Spec, load_spec
from ..store.atomic import check_writable_file, write_file_atomic
from ..store.policies import PolicySet, read_policies
from .controller import Controller
from .results import SynthesisResult

#: the version of the exported table (``cfabs_controller``)
TABLE_VERSION = 1
FORMATS = ("json", "c")
#: the relative tolerance of the top edge of a grid (``BoxGrid.cells``: the last cell includes hi)
EDGE_RTOL = 1e-12
#: the C expression of each φ of the spec (``cfabs.network.nonlinear.PHI``), in terms of ``v``
C_PHI = {"sin": "sin(v)", "cos": "cos(v)", "tanh": "tanh(v)", "atan": "atan(v)",
         "sigmoid": "0.5 * (1.0 + tanh(0.5 * v))", "relu": "fmax(v, 0.0)"}

QUANTISER = {
    "cell": "per axis d of a subsystem: k_d = floor((x_d - lo[d]) / width[d]); if |x_d - hi[d]| <= 1e-12 * "
            "max(1, |hi[d]|) and k_d == count[d] then k_d = count[d] - 1 (the last cell includes hi[d] = lo[d] + "
            "width[d] * count[d]); x is in the grid when 0 <= k_d < count[d] on every axis, else its cell is -1",
    "index": "cell = ((k_0 * count[1] + k_1) * count[2] + k_2) ... (row-major, the last axis fastest); "
             "representatives[cell] is the cell's centre",
    "centre": "Pi_x(x): clamp each x_d to [lo[d], hi[d]], then centre_d = lo[d] + (k_d + 0.5) * width[d] with "
              "k_d = min(max(floor((x_d - lo[d]) / width[d]), 0), count[d] - 1)",
    "internal": "Pi_w(w), per internal coordinate r: t = round_half_even((w_r - start[r]) / step[r]) clamped to "
                "[0, count[r] - 1] (t = 0 where step[r] = 0); Pi_w(w)_r = start[r] + step[r] * t",
}
INTERFACE = ("u_i = min(max(K_i (x_i - xhat_i) + nu_hat_i, input_bounds_i[:, 0]), input_bounds_i[:, 1]) with "
             "nu_hat_i = tables[table_i].nu_hat[row][cell_i(xhat_i)], row = 0 if stationary else j (the M-step, "
             "0 <= j < horizon); a null bound is not clipped; with clip false u_i is not clipped at all; u is "
             "applied at time jM + M - 1 (zero at the other times of the M-step)")
TRACKER = ("xhat(0) = Pi_x(x(0)). At M-step j >= 1, from x_prev = x((j-1)M), x = x(jM), the applied u_prev and "
           "the nu_hat_prev of M-step j-1: w = G_a x_prev, what_i = Pi_w((G_a xhat)_i); with f_i(z, v, w) = A_i z + "
           "B_i v + D_i w + constant_i [+ E_i phi_i(F_i z)]: y_i = f_i(xhat_i, nu_hat_prev_i, what_i) + (x_i - "
           "f_i(x_prev_i, u_prev_i, w_i)) [+ E_d,i (Pi_d(d_i) - d_i), d the measured disturbance]; subsystem i "
           "is in the sink (no longer covered by the guarantee) from the first y_i outside its grid on; "
           "xhat_i = Pi_x(y_i)")


def _num(v: float) -> float | None:
    """A JSON number; None for ±inf (an unbounded side)."""
    return float(v) if math.isfinite(v) else None


def _rows(a: np.ndarray) -> list[Any]:
    return np.asarray(a, dtype=float).tolist()


def _guarantee(policies: SynthesisResult | PolicySet) -> tuple[Any, Any, str]:
    """(guarantee, objective, source) recorded with the policies (None where none was computed)."""
    if isinstance(policies, SynthesisResult):
        man, source = policies.manifest(), "in memory"
    else:
        man, source = policies.manifest, str(policies.path)
    g = man.get("guarantee")
    keep = ("objective", "route", "lower", "vacuous", "horizon", "epsilon", "network_value", "derivation")
    out = None if not isinstance(g, dict) else {k: g.get(k) for k in keep if k in g}
    return out, man.get("objective"), source


def controller_table(spec: Spec | str | Path, policies: SynthesisResult | PolicySet | str | Path, *,
                     clip: bool = True) -> dict[str, Any]:
    """The exported controller as plain JSON values (the document :func:`export_controller` writes).

    Parameters
    ----------
    spec : Spec or path
    policies : SynthesisResult, PolicySet or policies directory
        Checked against ``spec`` by hash, as for :class:`~cfabs.control.controller.Controller`.
    clip : bool
        Whether the deployed input is clipped to U (recorded as ``clip``; default, as the Controller).

    Returns
    -------
    dict
        Keys ``cfabs_controller`` (the version), ``spec``, ``M``, ``horizon``, ``stationary``, ``clip``,
        ``quantiser``, ``interface``, ``tracker``, ``tables``, ``subsystems``, ``coupling``, ``guarantee``,
        ``objective``, ``clipping`` (:meth:`Controller.clip_check`).
    """
    s = spec if isinstance(spec, Spec) else load_spec(spec)
    if not isinstance(policies, (SynthesisResult, PolicySet)):
        policies = read_policies(policies, s)  # read once: the Controller and the guarantee below share it
    ctrl = Controller(s, policies, clip=clip)
    T = ctrl.horizon
    guarantee, objective, source = _guarantee(policies)
    pols = [np.asarray(p[:T]) for p in ctrl._policy]
    stationary = all(bool(np.all(p == p[:1])) for p in pols)
    tables: list[dict[str, Any]] = []
    keys: dict[bytes, int] = {}
    subsystems = []
    for i, a in enumerate(ctrl.lifted.subsystems):
        g = a.state_grid
        grid = {"lo": _rows(g.lo), "width": _rows(g.widths), "count": [int(c) for c in g.counts],
                "hi": _rows(g.hi)}
        table = None
        if a.m:
            pol = pols[i][:1] if stationary else pols[i]
            h = hashlib.sha256()
            for arr in (pol.astype(np.int64), ctrl._inputs[i], g.lo, g.widths, g.counts.astype(np.int64)):
                h.update(np.ascontiguousarray(arr).tobytes())
            key = h.digest()
            if key not in keys:
                keys[key] = len(tables)
                tables.append({"grid": dict(grid, representatives=_rows(g.centres())),
                               "nu_hat": _rows(ctrl._inputs[i][pol])})
            table = keys[key]
        nl = a.nonlinear
        dist = None
        if a.disturbance_gain is not None and a.disturbance_grid is not None:
            dg = a.disturbance_grid
            dist = {"offset": int(ctrl._do[i]), "gain": _rows(a.disturbance_gain),
                    "grid": ({"values": [_rows(v) for v in dg.axes]} if hasattr(dg, "axes") else
                             {"start": _rows(dg.starts), "step": _rows(dg.steps), "count": [int(c) for c in dg.counts]})}
        bounds = ctrl.input_bounds[ctrl._mo[i]:ctrl._mo[i + 1]]
        ig = a.internal_grid
        subsystems.append({
            "name": a.name, "n": a.n, "m": a.m, "state_offset": int(ctrl._xo[i]), "input_offset": int(ctrl._mo[i]),
            "internal_offset": int(ctrl._wo[i]), "grid": grid, "table": table,
            "K": _rows(np.asarray(a.K, dtype=float).reshape(a.m, a.n)),
            "input_bounds": [[_num(lo), _num(hi)] for lo, hi in bounds],
            "input_map": list(a.input_map) if a.input_map is not None else None,
            "input_points": _rows(a.input_points) if a.input_points is not None else None,
            "A": _rows(a.A), "B": _rows(a.B), "D": _rows(a.D), "constant": _rows(a.constant),
            "internal_grid": {"start": _rows(ig.starts), "step": _rows(ig.steps), "count": [int(c) for c in ig.counts]},
            "nonlinear": None if nl is None else {"E": _rows(nl.E), "F": _rows(nl.F), "phi": nl.phi},
            "disturbance": dist,
        })
    G = sp.csr_matrix(ctrl._Ga)
    return {
        "cfabs_controller": TABLE_VERSION,
        "spec": {"name": s.name, "sha256": s.text_hash, "source": None if s.source is None else str(s.source)},
        "policies": source,
        "M": ctrl.M, "horizon": T, "stationary": stationary, "clip": ctrl.clip,
        "state_dim": int(ctrl._xo[-1]), "input_dim": int(ctrl._mo[-1]), "internal_dim": int(ctrl._wo[-1]),
        "disturbance_dim": int(ctrl._do[-1]),
        "quantiser": QUANTISER, "interface": INTERFACE, "tracker": TRACKER,
        "tables": tables, "subsystems": subsystems,
        "coupling": {"G_a": {"shape": [int(G.shape[0]), int(G.shape[1])], "indptr": G.indptr.tolist(),
                             "indices": G.indices.tolist(), "data": _rows(G.data)}},
        "guarantee": guarantee, "objective": objective,
        "clipping": ctrl.clip_check().to_dict(),
    }


# ----------------------------------------------------------------------------- C


def _c(v: float) -> str:
    """A C double literal that reads back as ``v`` exactly (repr is the shortest round-trip form)."""
    f = float(v)
    if not math.isfinite(f):
        return "INFINITY" if f > 0 else "-INFINITY"
    r = repr(f)
    return r if any(ch in r for ch in ".en") else r + ".0"


def _c_array(ctype: str, name: str, values: list[Any], per_line: int = 8) -> str:
    vals = values or [0]  # C has no empty arrays
    fmt = (lambda v: str(int(v))) if ctype in ("int", "long") else _c
    lines = [", ".join(fmt(v) for v in vals[k:k + per_line]) for k in range(0, len(vals), per_line)]
    return f"static const {ctype} {name}[{len(vals)}] = {{\n    " + ",\n    ".join(lines) + "\n};\n"


def _flat(a: Any) -> list[Any]:
    return np.asarray(a, dtype=float).reshape(-1).tolist()


def c_header(doc: dict[str, Any]) -> str:
    """The C header of an exported controller (:func:`controller_table`): static const tables and C99 functions.

    Raises
    ------
    UsageError
        The spec has an external disturbance (the header does not implement Π_d; export JSON instead).
    """
    subs = doc["subsystems"]
    if any(a["disturbance"] is not None for a in subs):
        raise UsageError("the C header does not implement the disturbance quantiser Π_d (the spec has a "
                         "disturbance:); export --format json instead")
    N = len(subs)
    NX, NU, NW = doc["state_dim"], doc["input_dim"], doc["internal_dim"]
    name = str(doc["spec"]["name"]).replace("*/", "* /")
    out = [f"/* cfabs controller of spec {name} (sha256 {doc['spec']['sha256']}), generated by "
           "`cfabs export`; do not edit.\n",
           " *\n * Loop (docs/controller.md): cfabs_controller c; cfabs_reset(&c, x0); then at every M-step j\n"
           " *   observe x(jM); k = cfabs_step(&c, x, u); apply u at time jM + M - 1.\n"
           " * cfabs_step returns the number of input coordinates clipped to U (0: none), -1 past the horizon.\n",
           f" * Clipping: {doc['clipping']['statement']}\n",
           " * Guarantee: " + (f"P >= {doc['guarantee']['lower']!r} ({doc['guarantee'].get('objective')}, route "
                               f"{doc['guarantee'].get('route')})" if doc.get("guarantee") and
                               doc["guarantee"].get("lower") is not None else "none recorded with the policies")
           + "\n */\n",
           "#ifndef CFABS_CONTROLLER_H\n#define CFABS_CONTROLLER_H\n\n#include <math.h>\n\n",
           f"#define CFABS_N {N}\n#define CFABS_NX {NX}\n#define CFABS_NU {NU}\n#define CFABS_NW {NW}\n",
           f"#define CFABS_M {doc['M']}\n#define CFABS_HORIZON {doc['horizon']}\n"
           f"#define CFABS_STATIONARY {int(doc['stationary'])}\n#define CFABS_CLIP {int(doc['clip'])}\n"
           f"#define CFABS_EDGE_RTOL {_c(EDGE_RTOL)}\n\n"]
    xo = [a["state_offset"] for a in subs] + [NX]
    mo = [a["input_offset"] for a in subs] + [NU]
    wo = [a["internal_offset"] for a in subs] + [NW]
    out.append(_c_array("int", "cfabs_x_off", xo) + _c_array("int", "cfabs_u_off", mo) + _c_array("int", "cfabs_w_off", wo))
    lo = [v for a in subs for v in a["grid"]["lo"]]
    width = [v for a in subs for v in a["grid"]["width"]]
    hi = [v for a in subs for v in a["grid"]["hi"]]
    count = [c for a in subs for c in a["grid"]["count"]]
    out.append(_c_array("double", "cfabs_lo", lo) + _c_array("double", "cfabs_width", width)
               + _c_array("double", "cfabs_hi", hi) + _c_array("long", "cfabs_count", count))
    cells = [int(np.prod(a["grid"]["count"])) for a in subs]
    out.append(_c_array("long", "cfabs_cells", cells))
    bounds = [b for a in subs for b in a["input_bounds"]]
    out.append(_c_array("double", "cfabs_u_lo", [-math.inf if b[0] is None else b[0] for b in bounds])
               + _c_array("double", "cfabs_u_hi", [math.inf if b[1] is None else b[1] for b in bounds]))
    for t, tab in enumerate(doc["tables"]):
        out.append(_c_array("double", f"cfabs_nu_hat_{t}", _flat(tab["nu_hat"])))
    ptrs = ", ".join("0" if a["table"] is None else f"cfabs_nu_hat_{a['table']}" for a in subs)
    out.append(f"static const double *const cfabs_nu_hat[CFABS_N] = {{{ptrs}}};\n")
    # per-subsystem matrices, stacked with offsets: K (m x n), A (n x n), B (n x m), D (n x p), constant (n)
    for key in ("K", "A", "B", "D", "constant"):
        vals, offs = [], [0]
        for a in subs:
            vals += _flat(a[key])
            offs.append(len(vals))
        out.append(_c_array("double", f"cfabs_{key}", vals) + _c_array("int", f"cfabs_{key}_off", offs))
    ws = [v for a in subs for v in a["internal_grid"]["start"]]
    wst = [v for a in subs for v in a["internal_grid"]["step"]]
    wc = [c for a in subs for c in a["internal_grid"]["count"]]
    out.append(_c_array("double", "cfabs_w_start", ws) + _c_array("double", "cfabs_w_step", wst)
               + _c_array("long", "cfabs_w_count", wc))
    G = doc["coupling"]["G_a"]
    out.append(_c_array("int", "cfabs_G_indptr", G["indptr"]) + _c_array("int", "cfabs_G_indices", G["indices"])
               + _c_array("double", "cfabs_G_data", G["data"]))
    nl_vals: list[float] = []
    nl_E, nl_F, nl_q, nl_phi = [0], [0], [], []
    fvals: list[float] = []
    for a in subs:
        nl = a["nonlinear"]
        if nl is None:
            nl_q.append(0)
            nl_phi.append(-1)
        else:
            nl_vals += _flat(nl["E"])
            fvals += _flat(nl["F"])
            nl_q.append(len(nl["F"]))
            nl_phi.append(list(C_PHI).index(nl["phi"]))
        nl_E.append(len(nl_vals))
        nl_F.append(len(fvals))
    out.append(_c_array("double", "cfabs_E", nl_vals) + _c_array("int", "cfabs_E_off", nl_E)
               + _c_array("double", "cfabs_F", fvals) + _c_array("int", "cfabs_F_off", nl_F)
               + _c_array("int", "cfabs_q", nl_q) + _c_array("int", "cfabs_phi", nl_phi))
    phi_cases = "".join(f"    case {k}: return {expr};\n" for k, expr in enumerate(C_PHI.values()))
    maxn = max((a["n"] for a in subs), default=1)
    maxq = max(nl_q, default=0)
    out.append(_C_FUNCTIONS.replace("@PHI_CASES@", phi_cases).replace("@MAXN@", str(max(maxn, 1)))
               .replace("@MAXQ@", str(max(maxq, 1))))
    out.append("\n#endif /* CFABS_CONTROLLER_H */\n")
    return "".join(out)


_C_FUNCTIONS = r"""
static double cfabs_phi_eval(int kind, double v) {
    switch (kind) {
@PHI_CASES@    default: return 0.0;
    }
}

/* The cell of subsystem i holding its state xi (n_i values), or -1 outside its grid (docs/controller.md). */
static long cfabs_cell_index(int i, const double *xi) {
    long flat = 0;
    for (int d = cfabs_x_off[i]; d < cfabs_x_off[i + 1]; d++) {
        double v = xi[d - cfabs_x_off[i]];
        double k = floor((v - cfabs_lo[d]) / cfabs_width[d]);
        double c = (double)cfabs_count[d];
        if (fabs(v - cfabs_hi[d]) <= CFABS_EDGE_RTOL * fmax(1.0, fabs(cfabs_hi[d])) && k == c) k = c - 1.0;
        if (!(k >= 0.0 && k < c)) return -1;
        flat = flat * cfabs_count[d] + (long)k;
    }
    return flat;
}

/* Pi_x: the centre of the cell of xi clamped into the grid of subsystem i, written to out (n_i values). */
static void cfabs_quantize(int i, const double *xi, double *out) {
    for (int d = cfabs_x_off[i]; d < cfabs_x_off[i + 1]; d++) {
        double v = fmin(fmax(xi[d - cfabs_x_off[i]], cfabs_lo[d]), cfabs_hi[d]);
        double k = floor((v - cfabs_lo[d]) / cfabs_width[d]);
        k = fmin(fmax(k, 0.0), (double)cfabs_count[d] - 1.0);
        out[d - cfabs_x_off[i]] = cfabs_lo[d] + (k + 0.5) * cfabs_width[d];
    }
}

/* The stacked abstract inputs nu_hat at M-step step for the stacked abstract state x_hat; -1 past the horizon. */
static int cfabs_abstract_input(const double *x_hat, int step, double *nu_hat) {
    if (step < 0 || step >= CFABS_HORIZON) return -1;
    int row = CFABS_STATIONARY ? 0 : step;
    for (int i = 0; i < CFABS_N; i++) {
        int m = cfabs_u_off[i + 1] - cfabs_u_off[i];
        if (m == 0) continue;
        const double *xi = x_hat + cfabs_x_off[i];
        long k = cfabs_cell_index(i, xi);
        if (k < 0) {
            double c[@MAXN@];
            for (int d = cfabs_x_off[i]; d < cfabs_x_off[i + 1]; d++)
                c[d - cfabs_x_off[i]] = fmin(fmax(xi[d - cfabs_x_off[i]], cfabs_lo[d]), cfabs_hi[d]);
            k = cfabs_cell_index(i, c);
        }
        const double *tab = cfabs_nu_hat[i] + ((long)row * cfabs_cells[i] + k) * m;
        for (int l = 0; l < m; l++) nu_hat[cfabs_u_off[i] + l] = tab[l];
    }
    return 0;
}

/* u = K (x - x_hat) + nu_hat per subsystem (the interface, eq. (8.15) of the paper), clipped to U when
   CFABS_CLIP; returns the number of clipped coordinates, -1 past the horizon. nu_hat_out (may be 0) receives the abstract inputs. */
static int cfabs_input(const double *x, const double *x_hat, int step, double *u, double *nu_hat_out) {
    double nu_hat[CFABS_NU + 1];
    if (cfabs_abstract_input(x_hat, step, nu_hat) < 0) return -1;
    int clipped = 0;
    for (int i = 0; i < CFABS_N; i++) {
        int n = cfabs_x_off[i + 1] - cfabs_x_off[i];
        for (int l = cfabs_u_off[i]; l < cfabs_u_off[i + 1]; l++) {
            const double *K = cfabs_K + cfabs_K_off[i] + (l - cfabs_u_off[i]) * n;
            double acc = 0.0;
            for (int d = 0; d < n; d++) acc += K[d] * (x[cfabs_x_off[i] + d] - x_hat[cfabs_x_off[i] + d]);
            double v = nu_hat[l] + acc;
            if (CFABS_CLIP) {
                double c = fmin(fmax(v, cfabs_u_lo[l]), cfabs_u_hi[l]);
                clipped += c != v;
                v = c;
            }
            u[l] = v;
            if (nu_hat_out) nu_hat_out[l] = nu_hat[l];
        }
    }
    return clipped;
}

/* The running controller: x_hat follows the abstraction driven by the recovered noise (docs/controller.md). */
typedef struct {
    double x_hat[CFABS_NX];
    double x_prev[CFABS_NX];
    double u_prev[CFABS_NU + 1];
    double nu_hat_prev[CFABS_NU + 1];
    int step;
    int in_sink[CFABS_N];
    long clip_events;
} cfabs_controller;

static void cfabs_reset(cfabs_controller *c, const double *x0) {
    for (int i = 0; i < CFABS_N; i++) {
        cfabs_quantize(i, x0 + cfabs_x_off[i], c->x_hat + cfabs_x_off[i]);
        c->in_sink[i] = cfabs_cell_index(i, c->x_hat + cfabs_x_off[i]) < 0;
    }
    c->step = 0;
    c->clip_events = 0;
}

static void cfabs_matvec_G(const double *x, double *w) {
    for (int r = 0; r < CFABS_NW; r++) {
        double acc = 0.0;
        for (int k = cfabs_G_indptr[r]; k < cfabs_G_indptr[r + 1]; k++) acc += cfabs_G_data[k] * x[cfabs_G_indices[k]];
        w[r] = acc;
    }
}

/* f_i(z, v, w) = A_i z + D_i w + constant_i + B_i v + E_i phi(F_i z), written to y (n_i values). */
static void cfabs_f(int i, const double *z, const double *v, const double *w, double *y) {
    int n = cfabs_x_off[i + 1] - cfabs_x_off[i], m = cfabs_u_off[i + 1] - cfabs_u_off[i];
    int p = cfabs_w_off[i + 1] - cfabs_w_off[i], q = cfabs_q[i];
    double phi[@MAXQ@];
    for (int r = 0; r < q; r++) {
        double acc = 0.0;
        for (int d = 0; d < n; d++) acc += cfabs_F[cfabs_F_off[i] + r * n + d] * z[d];
        phi[r] = cfabs_phi_eval(cfabs_phi[i], acc);
    }
    for (int a = 0; a < n; a++) {
        double s = 0.0;
        for (int d = 0; d < n; d++) s += cfabs_A[cfabs_A_off[i] + a * n + d] * z[d];
        double t = 0.0;
        for (int d = 0; d < p; d++) t += cfabs_D[cfabs_D_off[i] + a * p + d] * w[d];
        double yv = s + t + cfabs_constant[cfabs_constant_off[i] + a];
        if (m) {
            double b = 0.0;
            for (int d = 0; d < m; d++) b += cfabs_B[cfabs_B_off[i] + a * m + d] * v[d];
            yv += b;
        }
        if (q) {
            double e = 0.0;
            for (int r = 0; r < q; r++) e += cfabs_E[cfabs_E_off[i] + a * q + r] * phi[r];
            yv += e;
        }
        y[a] = yv;
    }
}

static void cfabs_advance(cfabs_controller *c, const double *x) {
    double w[CFABS_NW + 1], wh[CFABS_NW + 1], y[@MAXN@], yh[@MAXN@];
    cfabs_matvec_G(c->x_prev, w);
    cfabs_matvec_G(c->x_hat, wh);
    for (int r = 0; r < CFABS_NW; r++) {
        double t = cfabs_w_step[r] > 0.0 ? nearbyint((wh[r] - cfabs_w_start[r]) / cfabs_w_step[r]) : 0.0;
        t = fmin(fmax(t, 0.0), (double)cfabs_w_count[r] - 1.0);
        wh[r] = cfabs_w_start[r] + cfabs_w_step[r] * t;
    }
    for (int i = 0; i < CFABS_N; i++) {
        int o = cfabs_x_off[i], n = cfabs_x_off[i + 1] - o;
        cfabs_f(i, c->x_prev + o, c->u_prev + cfabs_u_off[i], w + cfabs_w_off[i], y);
        cfabs_f(i, c->x_hat + o, c->nu_hat_prev + cfabs_u_off[i], wh + cfabs_w_off[i], yh);
        for (int d = 0; d < n; d++) yh[d] = yh[d] + (x[o + d] - y[d]);
        if (cfabs_cell_index(i, yh) < 0) c->in_sink[i] = 1;
        cfabs_quantize(i, yh, c->x_hat + o);
    }
}

/* Observe x(jM), advance x_hat (j > 0), write u = nu(jM + M - 1); returns the clipped coordinates, -1 past the
   horizon (nothing changes then). */
static int cfabs_step(cfabs_controller *c, const double *x, double *u) {
    if (c->step >= CFABS_HORIZON) return -1;
    if (c->step > 0) cfabs_advance(c, x);
    int k = cfabs_input(x, c->x_hat, c->step, u, c->nu_hat_prev);
    if (k > 0) c->clip_events++;
    for (int d = 0; d < CFABS_NX; d++) c->x_prev[d] = x[d];
    for (int l = 0; l < CFABS_NU; l++) c->u_prev[l] = u[l];
    c->step++;
    return k;
}
"""


def write_table(doc: dict[str, Any], out: str | Path, format: Literal["json", "c"] = "json", *,
                force: bool = False) -> Path:
    """Write the table of :func:`controller_table` as JSON or as a C header, atomically; returns ``out``.

    Raises
    ------
    UsageError
        An unknown ``format``; a disturbance with ``format="c"`` (nothing is written).
    OutputExistsError
        ``out`` exists and ``force`` is false.
    """
    if format not in FORMATS:
        raise UsageError(f"format: expected one of {', '.join(FORMATS)}, found {format!r}")
    check_writable_file(out, force=force)
    text = json.dumps(doc, indent=1, allow_nan=False) + "\n" if format == "json" else c_header(doc)
    return write_file_atomic(out, text)


def export_controller(spec: Spec | str | Path, policies: SynthesisResult | PolicySet | str | Path, out: str | Path,
                      format: Literal["json", "c"] = "json", *, force: bool = False, clip: bool = True) -> Path:
    """Write the controller as a JSON lookup table or a C header, atomically (docs/controller.md, "Export").

    Parameters
    ----------
    spec : Spec or path
    policies : SynthesisResult, PolicySet or policies directory (``cfabs synthesize --out``)
    out : path
        The file to write (replaced in one step: a kill leaves the old file or none, never a part).
    format : {"json", "c"}
    force : bool
        Replace an existing ``out``.
    clip : bool
        Whether the deployed input is clipped to U (default).

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    UsageError
        An unknown ``format``; a disturbance with ``format="c"``.
    OutputExistsError
        ``out`` exists and ``force`` is false (exit 2).
    DataError
        Policies of another spec, or malformed ones.
    """
    if format not in FORMATS:
        raise UsageError(f"format: expected one of {', '.join(FORMATS)}, found {format!r}")
    check_writable_file(out, force=force)
    return write_table(controller_table(spec, policies, clip=clip), out, format, force=force)
