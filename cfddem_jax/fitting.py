"""Fitting drag constants to settling data: weighted least squares through the rows' simulations.

Each row i has a simulated mean speed u_i(theta) (theta: the logarithms of the fitted constants,
so that every constant stays positive) with a standard error s_i (the simulation's, from its
replicas and time series) and a measured speed m_i with uncertainty e_i (the data file's
``settling_velocity_err``, 0 where none is given). The fit minimises

    chi^2 = sum_i w_i r_i^2,   r_i = (u_i - m_i) / sigma_i,   sigma_i^2 = e_i^2 + s_i^2 + (b m_i)^2,

the weights w_i from the data file, b = ``BOX_ERROR`` the box's own relative numerical error; the
loss it reports is chi^2 / sum_i w_i. The simulation's
s_i are those of the first evaluation, held through the fit (they belong to the box, not to the
constants) and measured again at the optimum for the report.

Default optimizer: Levenberg-Marquardt from several starts run as one batch (every start's
trial point in the same batched rollout; one reverse pass gives each row's gradient,
:func:`cfddem_jax.calibration.jacobian_function`). Gauss-Newton steps follow a long, curved
valley (the a-b trade-off) where gradient steps crawl, and the starts spread in log space find
a better valley where one start would stop. ``lbfgs`` and ``adam`` remain, on one start.

At the best start: the covariance of theta from the Gauss-Newton approximation
(J^T W J)^-1, scaled by chi^2 / (rows - fitted) where that exceeds 1, gives ``params_std``; a
constant along a singular vector of W^1/2 J whose singular value is below 1e-3 of the largest is
reported as not determined by the data, and so is one whose standard deviation is as large as its
value or larger.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Callable, Dict, List, Optional

import numpy as np

METHODS = ("lm", "lbfgs", "adam")
CONSISTENT_WITHIN = 2.0  # rows within this many combined standard uncertainties are consistent
SINGULAR = 1e-3  # smallest / largest singular value below which a direction is not determined
# The box's numerical error, relative: the largest of the convergence study (0.09 %, docs/calibration.md),
# rounded up. Part of every row's uncertainty, so exact data fit by a near-exact box keep a finite chi^2.
BOX_ERROR = 1e-3


@dataclass
class FitResult:
    params: Dict[str, float]
    loss: float
    history: List[float]
    iterations: int
    converged: bool
    speeds: List[float]
    initial_speeds: List[float] = dataclasses.field(default_factory=list)  # at the starting constants
    method: str = "lm"
    evaluations: int = 0  # batched evaluations (each runs every start's rows, all replicas)
    # iterations: batched evaluations after the first, until every start stopped (lm) or the one
    # start did; history: the best start's chi^2 / sum w at each, until that start stopped.
    reason: str = ""
    params_std: Dict[str, float] = dataclasses.field(default_factory=dict)
    speeds_err: List[float] = dataclasses.field(default_factory=list)  # the simulation's standard error, m/s
    row_residuals: List[float] = dataclasses.field(default_factory=list)  # (simulated - measured) / measured
    row_uncertainty: List[float] = dataclasses.field(default_factory=list)  # sigma_i / measured
    consistent: bool = False  # every row within CONSISTENT_WITHIN sigma_i
    chi2: float = 0.0
    dof: int = 0
    singular_values: List[float] = dataclasses.field(default_factory=list)
    undetermined: List[str] = dataclasses.field(default_factory=list)
    starts: List[dict] = dataclasses.field(default_factory=list)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)


def start_points(theta0, starts: int, spread: float = 0.4):
    """``starts`` points in log space: ``theta0`` first, then ``theta0 + spread * s_k`` with s_k
    vectors of alternating signs (k = 1: +-+-..., k = 2: -+-+..., k = 3: all +, k = 4: all -, then
    the pattern again at twice the spread), so the first two cross the a-b valley on either side."""
    theta0 = np.asarray(theta0, float)
    p = theta0.size
    alternating = np.array([(-1.0) ** j for j in range(p)])
    patterns = [alternating, -alternating, np.ones(p), -np.ones(p)]
    points = [theta0]
    for k in range(1, starts):
        points.append(theta0 + spread * (1 + (k - 1) // 4) * patterns[(k - 1) % 4])
    return np.stack(points)


def uncertainty(jac, residuals, fitted, values, dof):
    """``(params_std, singular_values, undetermined)`` from the weighted Jacobian ``jac`` (rows,
    fitted) of theta = log constants and the weighted residuals at the optimum."""
    if not len(fitted):
        return {}, [], []
    _, s, vt = np.linalg.svd(jac, full_matrices=True)
    s = np.concatenate([s, np.zeros(vt.shape[0] - s.size)])  # fewer rows than constants: a null space
    chi2 = float(residuals @ residuals)
    scale = max(1.0, chi2 / dof) if dof > 0 else 1.0
    weak = s < SINGULAR * s[0] if s[0] > 0 else np.ones_like(s, bool)
    # A constant with a share (|V_jk| > 0.1) in an undetermined direction k is not determined.
    loose = [bool(np.any(weak & (np.abs(vt[:, j]) > 0.1))) for j in range(len(fitted))]
    undetermined = [name for name, bad in zip(fitted, loose) if bad]
    # var(theta_j) = sum_k V_jk^2 / s_k^2 (scaled); infinite along a direction the data do not fix.
    var = np.array([math.inf if loose[j] else float(np.sum(vt[~weak, j] ** 2 / s[~weak] ** 2))
                    for j in range(len(fitted))]) * scale
    std = {name: float(values[name] * math.sqrt(v)) if math.isfinite(v) else math.inf for name, v in zip(fitted, var)}
    # So is one the data leave uncertain by its own size or more (a long valley short of singular).
    undetermined += [name for name in fitted if name not in undetermined and not std[name] < values[name]]
    return std, [float(x) for x in s], undetermined


def fit(prob, iterations: int = 200, method: str = "lm", starts: int = 3, lr: float = 0.05, rtol: float = 1e-4,
        atol: float = 1e-10, patience: int = 3, max_step: float = 0.25, callback: Optional[Callable] = None
        ) -> FitResult:
    """Fit ``prob.fit`` (a :class:`cfddem_jax.calibration.Problem`); at most ``iterations`` batched
    evaluations after the first.

    ``method="lm"`` (default): Levenberg-Marquardt from ``starts`` points (:func:`start_points`;
    the first is the problem's starting constants), every step capped at ``max_step`` in each
    log-constant; a start converges when the undamped Gauss-Newton step would lower its chi^2 by
    less than ``rtol`` (relative), when an accepted step changed chi^2 by less than ``rtol`` while
    moving under 1e-3 (or did so ``patience`` times), when its step shrank below 1e-6, when it comes
    within 1e-2 (log) of a start that has converged, or when chi^2 / sum w fell below ``atol``.
    ``"lbfgs"``: ``optax.scale_by_lbfgs`` directions with a backtracking (Armijo) line search;
    ``"adam"``: ``optax.adam`` with a learning rate decaying from ``lr``; both from the first
    start only, and converged under the same ``rtol`` / ``patience`` rule.
    ``callback(iteration, loss, values)`` reports the best start's progress.
    """
    from . import calibration as cal
    from .step import SimulationError

    if iterations < 1:
        raise ValueError(f"iterations = {iterations}: must be >= 1")
    if method not in METHODS:
        raise ValueError(f"method = {method!r}: must be one of {', '.join(METHODS)}")
    if not (isinstance(starts, int) and starts >= 1):
        raise ValueError(f"starts = {starts!r}: must be an integer >= 1")
    if not prob.fit:
        raise ValueError("nothing to fit: the problem's fit names no constant")
    starts = starts if method == "lm" else 1
    fitted = list(prob.fit)
    measured = np.array([r.settling_velocity for r in prob.rows])
    data_err = np.array([r.settling_velocity_err or 0.0 for r in prob.rows])
    weight = np.array([r.weight for r in prob.rows])
    total = float(weight.sum())
    f = cal.jacobian_function(prob, starts)
    counter = [0]

    def run(theta):
        """Means (S, rows), se (S, rows), jacobian (S, rows, p), errors per start (None where it ran)."""
        counter[0] += 1
        s, jac, diag = f(np.asarray(theta, prob.dtype))
        s, jac = np.asarray(s, float), np.asarray(jac, float)
        errors = []
        members = prob.members
        for k in range(theta.shape[0]):
            one = _slice(diag, k * members, (k + 1) * members)
            try:
                cal.check_runs(prob, one)
                if not (np.all(np.isfinite(s[k])) and np.all(np.isfinite(jac[k]))):
                    raise SimulationError("NaN in the simulated speeds or their gradient at constants "
                                          + ", ".join(f"{n}={v:.6g}" for n, v in _values(prob, theta[k]).items()))
                errors.append(None)
            except SimulationError as err:
                errors.append(err)
        stats = [cal.row_statistics(s[k]) for k in range(theta.shape[0])]
        return np.array([m for m, _ in stats]), np.array([e for _, e in stats]), jac, errors

    theta0 = np.asarray(cal.theta_of(prob), float)
    points = start_points(theta0, starts)
    means, se, jac, errors = run(points)
    if errors[0] is not None:
        raise errors[0]
    initial_speeds = [float(x) for x in means[0]]
    sigma = np.sqrt(data_err**2 + se[0] ** 2 + (BOX_ERROR * measured) ** 2)
    root_w = np.sqrt(weight)

    def weighted(mean_row, jac_row):
        return root_w * (mean_row - measured) / sigma, (root_w / sigma)[:, None] * jac_row

    if method == "lm":
        theta, at_best, history, it, converged, reason, start_log = _levenberg_marquardt(
            run, points, means, se, jac, errors, weighted, total, iterations, rtol, atol, patience, max_step,
            callback, prob)
    else:
        theta, at_best, history, it, converged, reason, start_log = _gradient_method(
            run, points[:1], means, se, jac, weighted, total, iterations, method, lr, rtol, atol, patience,
            max_step, callback, prob)
    # The report at the optimum, from the evaluation that reached it: speeds, standard errors, Jacobian.
    best_means, best_se, best_jac = at_best
    r, jr = weighted(best_means, best_jac)
    chi2 = float(r @ r)
    sigma_now = np.sqrt(data_err**2 + best_se**2 + (BOX_ERROR * measured) ** 2)
    dof = len(measured) - len(fitted)
    values = _values(prob, theta)
    std, singular, undetermined = uncertainty(jr, r, fitted, values, dof)
    return FitResult(
        params=values, loss=chi2 / total, history=history, iterations=it, converged=converged,
        speeds=[float(x) for x in best_means], initial_speeds=initial_speeds, method=method,
        evaluations=counter[0], reason=reason, params_std=std, speeds_err=[float(x) for x in best_se],
        row_residuals=[float(x) for x in (best_means - measured) / measured],
        row_uncertainty=[float(x) for x in sigma_now / measured],
        consistent=bool(np.all(np.abs(best_means - measured) <= CONSISTENT_WITHIN * sigma_now)),
        chi2=chi2, dof=dof, singular_values=singular, undetermined=undetermined, starts=start_log)


def _levenberg_marquardt(run, points, means, se, jac, errors, weighted, total, iterations, rtol, atol, patience,
                         max_step, callback, prob):
    n_starts, p = points.shape
    theta = points.copy()
    at = [(means[k], se[k], jac[k]) for k in range(n_starts)]  # each start's evaluation at its point
    alive = np.array([e is None for e in errors])
    r = [None] * n_starts
    jr = [None] * n_starts
    cost = np.full(n_starts, math.inf)
    for k in np.flatnonzero(alive):
        r[k], jr[k] = weighted(means[k], jac[k])
        cost[k] = float(r[k] @ r[k])
    lam = np.full(n_starts, 1e-3)
    quiet = np.zeros(n_starts, int)
    done = ~alive
    converged = np.zeros(n_starts, bool)
    reason = ["the run failed its checks at this start" if not a else "iteration limit" for a in alive]
    histories = [[c / total] if a else [] for c, a in zip(cost, alive)]
    it = 0
    for it in range(1, iterations + 1):
        best = int(np.argmin(cost))
        if callback is not None:
            callback(it, cost[best] / total, _values(prob, theta[best]))
        for k in np.flatnonzero(~done):
            if cost[k] / total < atol:
                done[k], converged[k], reason[k] = True, True, f"loss below {atol:g}"
        trial = theta.copy()
        best = int(np.argmin(np.where(converged, cost, np.inf))) if converged.any() else None
        for k in np.flatnonzero(~done):
            if best is not None and float(np.max(np.abs(theta[k] - theta[best]))) < 1e-2:
                # In the basin of a start that has converged: its minimum, found again.
                done[k], converged[k], reason[k] = True, True, f"joined start {best + 1}'s minimum"
                continue
            a = jr[k].T @ jr[k]
            g = jr[k].T @ r[k]
            # The undamped Gauss-Newton step's predicted decrease g^T A^+ g: below rtol, this is the minimum.
            if float(g @ np.linalg.lstsq(a, g, rcond=None)[0]) <= rtol * cost[k]:
                done[k], converged[k] = True, True
                reason[k] = f"the Gauss-Newton step would lower chi^2 by less than {rtol:g} (relative)"
                continue
            step = -np.linalg.solve(a + lam[k] * np.diag(np.diag(a)) + 1e-12 * np.trace(a) / p * np.eye(p), g)
            size = float(np.max(np.abs(step)))
            if size > max_step:
                step *= max_step / size
            trial[k] = theta[k] + step
        if done.all():
            break
        means, se, jac, errors = run(trial)
        for k in np.flatnonzero(~done):
            if errors[k] is None:
                rk, jk = weighted(means[k], jac[k])
                new = float(rk @ rk)
            else:
                new = math.inf
            if new < cost[k]:
                change = (cost[k] - new) / cost[k]
                moved = float(np.max(np.abs(trial[k] - theta[k])))
                theta[k], r[k], jr[k], cost[k], at[k] = trial[k], rk, jk, new, (means[k], se[k], jac[k])
                lam[k] = max(lam[k] / 3.0, 1e-9)
                quiet[k] = quiet[k] + 1 if change <= rtol else 0
                if quiet[k] and moved < 1e-3:
                    done[k], converged[k], reason[k] = True, True, (f"relative chi^2 change below {rtol:g} "
                                                                    "in a step below 1e-3 in every log-constant")
                elif quiet[k] >= patience:
                    done[k], converged[k], reason[k] = True, True, (f"relative chi^2 change below {rtol:g} for "
                                                                    f"{patience} steps")
                elif moved < 1e-6:
                    done[k], converged[k], reason[k] = True, True, "step below 1e-6 in every log-constant"
            else:
                lam[k] *= 4.0
                if lam[k] > 1e8:
                    # No damped step lowers chi^2: a minimum to round-off where it had stopped changing.
                    done[k], converged[k] = True, quiet[k] > 0
                    reason[k] = "no step lowers chi^2" + (" (chi^2 already steady)" if quiet[k] > 0 else "")
            histories[k].append(cost[k] / total)
    best = int(np.argmin(cost))
    log = [dict(start=_values(prob, points[k]), params=_values(prob, theta[k]), loss=cost[k] / total,
                converged=bool(converged[k]), reason=reason[k]) for k in range(n_starts)]
    return theta[best], at[best], histories[best], it, bool(converged[best]), reason[best], log


def _gradient_method(run, points, means, se, jac, weighted, total, iterations, method, lr, rtol, atol, patience,
                     max_step, callback, prob):
    """One start with optax's L-BFGS (and a backtracking line search) or adam on chi^2 / sum w."""
    import optax

    def evaluate(theta):
        m, e, j, errors = run(theta[None])
        if errors[0] is not None:
            return None
        r, jr = weighted(m[0], j[0])
        return float(r @ r) / total, 2.0 * (jr.T @ r) / total, (m[0], e[0], j[0])

    theta = points[0].copy()
    r, jr = weighted(means[0], jac[0])
    current = (float(r @ r) / total, 2.0 * (jr.T @ r) / total, (means[0], se[0], jac[0]))
    if method == "adam":
        opt = optax.adam(optax.exponential_decay(lr, transition_steps=max(1, iterations // 4), decay_rate=0.5))
    else:
        opt = optax.scale_by_lbfgs()
    state = opt.init(theta)
    history, quiet, converged, reason = [], 0, False, "iteration limit"
    best = (current[0], theta, current[2])
    it = 0
    for it in range(1, iterations + 1):
        loss = current[0]
        history.append(loss)
        if loss < best[0]:
            best = (loss, theta, current[2])
        if callback is not None:
            callback(it, loss, _values(prob, theta))
        if loss < atol:
            converged, reason = True, f"loss below {atol:g}"
            break
        if len(history) > 1 and abs(history[-2] - loss) <= rtol * max(history[-2], 1e-300):
            quiet += 1
            if quiet >= patience:
                converged, reason = True, f"relative loss change below {rtol:g} for {patience} iterations"
                break
        else:
            quiet = 0
        if it == iterations:
            break
        grad = current[1]
        if method == "adam":
            updates, state = opt.update(grad, state, theta)
            theta = np.asarray(optax.apply_updates(theta, updates))
            current = evaluate(theta)
            if current is None:  # adam cannot step back: a failed run ends the fit
                reason = "a run failed its checks"
                break
            continue
        direction, new_state = opt.update(grad, state, theta)
        down = -np.asarray(direction)
        if not float(grad @ down) < 0.0:
            # The curvature pairs stopped describing a convex model: restart from steepest descent.
            new_state = opt.update(grad, opt.init(theta), theta)[1]
            down = -grad
        state = new_state
        size = float(np.max(np.abs(down)))
        if size > max_step:
            down, size = down * (max_step / size), max_step
        slope, t, moved = float(grad @ down), 1.0, None
        for _ in range(10):
            if t * size < 1e-8:
                break
            result = evaluate(theta + t * down)
            if result is not None and result[0] <= loss + 1e-4 * t * slope:
                moved = (theta + t * down, result)
                break
            t *= 0.5
        if moved is None:
            converged = quiet > 0
            reason = "line search found no decrease" + (" (loss already steady)" if converged else "")
            break
        theta, current = moved
    log = [dict(start=_values(prob, points[0]), params=_values(prob, best[1]), loss=best[0], converged=converged,
                reason=reason)]
    return best[1], best[2], history, it, converged, reason, log


def _slice(tree, lo, hi):
    import jax

    return jax.tree_util.tree_map(lambda x: x[lo:hi], tree)


def _values(prob, theta) -> Dict[str, float]:
    out = {k: float(v) for k, v in prob.fixed.items()}
    for k, name in enumerate(prob.fit):
        out[name] = float(np.exp(np.asarray(theta)[k]))
    return out
