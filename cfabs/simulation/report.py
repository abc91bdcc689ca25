"""What ``cfabs simulate`` reports: events with Clopper–Pearson intervals against their bounds, and the verdict."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.special import betaincinv

from ..errors import UsageError
from ..spec import Spec

#: confidence level of the Clopper–Pearson intervals
LEVEL = 0.99


def clopper_pearson(k: int, n: int, level: float = LEVEL) -> tuple[float, float]:
    """Exact (Clopper–Pearson) two-sided interval for a binomial proportion k / n.

    ``lo = Beta(a/2; k, n−k+1)`` (0 when k = 0), ``hi = Beta(1−a/2; k+1, n−k)``
    (1 when k = n), with a = 1 − level.
    """
    if n <= 0:
        raise UsageError(f"a confidence interval needs at least one run, found n = {n}", "runs")
    a = 1.0 - level
    # Beta quantiles: scipy.stats.beta.ppf(q, a, b) is scipy.special.betaincinv(a, b, q)
    lo = 0.0 if k == 0 else float(betaincinv(k, n - k + 1, a / 2))
    hi = 1.0 if k == n else float(betaincinv(k + 1, n - k, 1 - a / 2))
    return lo, hi


@dataclass(frozen=True)
class EventCheck:
    """One simulated event, its frequency, interval and the bound it is compared with."""

    event: str
    description: str
    count: int
    runs: int
    bound: float | None
    bound_name: str
    level: float = LEVEL

    @property
    def frequency(self) -> float:
        return self.count / self.runs

    @property
    def interval(self) -> tuple[float, float]:
        return clopper_pearson(self.count, self.runs, self.level)

    @property
    def violated(self) -> bool:
        """True when the lower end of the interval lies above the bound."""
        return self.bound is not None and self.interval[0] > self.bound

    @property
    def status(self) -> str:
        if self.bound is None:
            return "no bound"
        return "VIOLATED" if self.violated else "consistent"

    def to_dict(self) -> dict[str, Any]:
        lo, hi = self.interval
        return {"event": self.event, "description": self.description, "count": self.count, "runs": self.runs,
                "frequency": self.frequency, "interval": [lo, hi], "level": self.level,
                "bound": self.bound, "bound_name": self.bound_name, "status": self.status}


@dataclass
class SimulationReport:
    """What ``cfabs simulate`` reports (see the module docstring for the events).

    Attributes
    ----------
    distances : ndarray, shape (runs, T_d + 1), float32
        ‖x(jM) − x̂(jM)‖ per run and M-step, x̂ the unbounded extension of the abstraction.
    sink_step : ndarray of int, shape (runs,)
        The M-step at which the finite abstraction entered the sink (T_d + 1 when never).
    samples_x, samples_xh : ndarray, shape (S, T_d + 1, n)
        Concrete and abstract (unbounded extension) states of the first S runs at k = jM.
    """

    spec: Spec
    epsilon: float
    horizon: int
    M: int
    runs: int
    seed: int | None
    input_mode: str
    distances: np.ndarray
    sink_step: np.ndarray
    sink_by_subsystem: dict[str, int]
    samples_x: np.ndarray
    samples_xh: np.ndarray
    theorem_bound: float | None
    combined_bound: float | None
    exit_mass: float | None
    guarantee_problem: str | None
    seconds: float
    batch_size: int
    notes: list[str] = field(default_factory=list)
    closed_loop: bool = False  # combined_bound / exit_mass are the closed-loop ones (under the runs' ν̂)
    open_loop_combined: float | None = None
    route: str = "eq. (3.4)"  # the proof behind combined_bound: "eq. (3.4)" or "envelope" (derivations §18)
    envelope_ratio: float | None = None  # largest ‖e_i(jM)‖_{P_i} / r_i(j), 1 ≤ j, before the sink (≤ 1, §18.3)
    envelope_network_radius: float | None = None
    safety: dict[str, Any] | None = None  # the policies' safety property: guarantee, route, unsafe_runs

    # -- counts ------------------------------------------------------------------
    @property
    def distance_exceeded(self) -> np.ndarray:
        """Per run: sup_{j ≤ T_d} ‖x(jM) − x̂(jM)‖ ≥ ε (unbounded extension)."""
        return np.any(self.distances >= self.epsilon, axis=1)

    @property
    def sunk(self) -> np.ndarray:
        """Per run: the finite abstraction entered the sink within T_d M-steps."""
        return self.sink_step <= self.horizon

    @property
    def violated_runs(self) -> np.ndarray:
        """Per run: the sink, or ‖x − x̂‖ ≥ ε at some j before the sink (the finite abstraction)."""
        before = np.arange(self.horizon + 1)[None, :] < self.sink_step[:, None]
        return self.sunk | np.any((self.distances >= self.epsilon) & before, axis=1)

    @property
    def checks(self) -> list[EventCheck]:
        tb = self.theorem_bound
        return [
            EventCheck("violation", "sup_j ‖x(jM) − x̂(jM)‖ ≥ ε or sink", int(self.violated_runs.sum()), self.runs,
                       self.combined_bound, ("closed-loop combined bound" if self.closed_loop else "combined bound")
                       + (" (envelope route: exit mass + row error)" if self.route == "envelope" else "")),
            EventCheck("distance", "sup_j ‖x(jM) − x̂(jM)‖ ≥ ε, abstraction on the unbounded lattice",
                       int(self.distance_exceeded.sum()),
                       self.runs, tb, "theorem bound (eq. (3.4))"),
            EventCheck("sink", "an abstract subsystem leaves its state set", int(self.sunk.sum()), self.runs,
                       self.exit_mass, "closed-loop exit mass" if self.closed_loop else "exit mass"),
            *self._safety_check(),
        ]

    def _safety_check(self) -> list[EventCheck]:
        """The synthesized safety property on the concrete network: its failures against 1 − the guarantee."""
        p = self.safety
        if p is None or p.get("unsafe_runs") is None:
            return []
        g = p.get("guarantee")
        return [EventCheck("unsafe", "some x(jM), j ≤ T, outside the policies' safe boxes (concrete network)",
                           int(p["unsafe_runs"]), self.runs, None if g is None else 1.0 - float(g),
                           "1 − synthesized guarantee")]

    @property
    def violation(self) -> EventCheck:
        return self.checks[0]

    @property
    def verdict(self) -> str:
        """``VIOLATED`` (some interval lies above its bound), ``no guarantee`` (no event has a bound below 1), or
        ``consistent`` (every bounded event's frequency is consistent with its bound; e.g. the synthesized safety
        guarantee alone, when eq. (3.4) has no certificates)."""
        checks = self.checks
        if any(c.violated for c in checks):
            return "VIOLATED"
        if not any(c.bound is not None and c.bound < 1.0 for c in checks):
            return "no guarantee"
        return "consistent"

    @property
    def headline_bound(self) -> float | None:
        return self.combined_bound if self.combined_bound is not None else self.theorem_bound

    @property
    def vacuous(self) -> bool:
        """True when there is no bound or the bound that covers the sink (else the theorem's) is ≥ 1."""
        b = self.headline_bound
        return b is None or b >= 1.0

    def coordinate_envelope(self) -> np.ndarray:
        """Per M-step and state coordinate the sure bound on |x_k(jM) − x̂_k(jM)| before the first exit.

        The envelopes the runs were checked against (:func:`cfabs.guarantee.envelope.subsystem_envelopes`,
        derivations §18.3), recomputed from the spec: ‖e_i(jM)‖_{P_i} ≤ r_i(j) bounds coordinate k of
        subsystem i by r_i(j)·sqrt((P_i⁻¹)_kk).

        Returns
        -------
        ndarray, shape (T_d + 1, n)
            Not finite where the envelope gives no bound (an unbounded slope range).
        """
        from ..guarantee.envelope import subsystem_envelopes
        from ..network.lift import lift

        env = subsystem_envelopes(lift(self.spec), self.horizon)
        r = env.per_step()  # (T_d + 1, N)
        scale = [np.sqrt(np.diag(np.linalg.inv(P))) for P in env.weights]
        with np.errstate(invalid="ignore"):  # inf · 0 where a subsystem's bound is infinite
            cols = [r[:, [i]] * s[None, :] for i, s in enumerate(scale)]
        return np.concatenate(cols, axis=1) if cols else np.zeros((self.horizon + 1, 0))

    def step_quantiles(self, qs: tuple[float, ...] = (0.5, 0.9, 0.99, 1.0)) -> list[dict[str, Any]]:
        """Per M-step: quantiles of ‖x − x̂‖ (unbounded extension) and the fraction of runs in the sink."""
        out = []
        for j in range(self.horizon + 1):
            col = self.distances[:, j].astype(float)
            row: dict[str, Any] = {"j": j, "k": j * self.M, "in_sink": float(np.mean(self.sink_step <= j))}
            for q in qs:
                row[f"q{round(100 * q)}"] = float(np.quantile(col, q))
            out.append(row)
        return out

    def to_dict(self) -> dict[str, Any]:
        checks = [c.to_dict() for c in self.checks]
        v, d, s = checks[:3]
        return {
            "spec": str(self.spec.source) if self.spec.source is not None else self.spec.name,
            "name": self.spec.name,
            "epsilon": self.epsilon, "horizon": self.horizon, "M": self.M, "runs": self.runs, "seed": self.seed,
            "inputs": self.input_mode, "level": LEVEL,
            "violation_frequency": v["frequency"], "violation_interval": v["interval"],
            "distance_frequency": d["frequency"], "distance_interval": d["interval"],
            "sink_frequency": s["frequency"], "sink_interval": s["interval"],
            "sink_by_subsystem": {k: c for k, c in self.sink_by_subsystem.items() if c},
            "theorem_bound": self.theorem_bound, "combined_bound": self.combined_bound, "exit_mass": self.exit_mass,
            "closed_loop": self.closed_loop, "open_loop_combined_bound": self.open_loop_combined,
            "checks": checks, "verdict": self.verdict, "vacuous": self.vacuous,
            "guarantee_problem": self.guarantee_problem, "route": self.route,
            "envelope_max_ratio": self.envelope_ratio, "envelope_network_radius": self.envelope_network_radius,
            "safety": None if self.safety is None else dict(self.safety, frequency=(
                None if self.safety.get("unsafe_runs") is None else 1.0 - self.safety["unsafe_runs"] / self.runs)),
            "per_step": self.step_quantiles(),
            "seconds": self.seconds, "batch_size": self.batch_size, "notes": list(self.notes),
        }
