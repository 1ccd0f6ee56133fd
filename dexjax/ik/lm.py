"""A generic, batched, box-constrained Levenberg-Marquardt solver in pure JAX.

Shape letters: N unknowns, M residuals, S starts.

The problem is ``min_x 0.5 * ||r(x, *args)||^2`` subject to ``lower <= x <= upper``, for any
residual function ``r: [N] -> [M]`` written for one problem; batches are made with ``jax.vmap``
at the call site (fingers x frames x sequences for retargeting, poses for an arm). Everything is
traced (no Python control flow on values), so ``solve`` compiles once per shape and runs inside
``jit``, ``vmap`` and ``lax.scan``.

Algorithm (Madsen, Nielsen and Tingleff 2004, "Methods for non-linear least squares problems",
Algorithm 3.16, with box constraints added):

- Jacobian ``J = d r / d x`` by forward mode (``jax.jvp`` vmapped over the N basis tangents, i.e.
  ``jax.jacfwd``, returning the residual from the same pass). Forward mode fits the shapes here:
  few unknowns (3-7), more residuals.
- Step: ``(J^T J + mu I) h = -J^T r`` on the free variables (below), solved by an unrolled Cholesky
  factorisation for N <= 16 (elementwise ops only, which vectorise well under vmap on CPU and GPU).
- Damping, Nielsen's rule: ``mu_0 = tau * max(diag(J^T J))``; with the gain ratio
  ``rho = (actual cost decrease) / (decrease predicted by the linear model)`` a step is accepted
  when ``rho > 0`` and then ``mu *= max(1/3, 1 - (2 rho - 1)^3)``, ``nu = 2``; a rejected step sets
  ``mu *= nu``, ``nu *= 2``. Unlike the classic x10 / /10 rule it changes mu smoothly with the
  model's quality, so there is no oscillation between over- and under-damped steps.
- Bounds, by projection (a projected LM with Bertsekas' active-set rule), not by a smooth
  reparametrisation such as ``x = mid + half * tanh(y)``. Why: in IK the optimum often lies *on* a
  bound (a straight finger at MCP = 0, an unreachable target clipped at a joint limit). A
  reparametrisation reaches a bound only as ``y -> inf``, with a vanishing gradient there, so
  convergence to an active bound is slow and the convergence test is ill-conditioned; it also
  distorts the metric of the problem and warm starts. Projection reaches the bound exactly, keeps
  the least-squares problem in the original variables and costs one clip. A variable that sits on a
  bound while the gradient pushes it outward is frozen for that step (removed from the linear
  system), so the projected step stays a descent direction; the others take the LM step, which is
  then clipped into the box, and the gain ratio uses the clipped step.
- Fixed budget: a ``lax.while_loop`` of at most ``max_iters`` iterations that exits when converged
  (under ``vmap`` the batch runs until every member has stopped; finished members are frozen).
- Converged flag: the cost is below ``cost_tol`` (the residual is zero to tolerance), or the
  projected gradient ``x - clip(x - g)`` has inf-norm <= ``gtol`` (first-order optimality on the
  box, which is where an unreachable target ends: the nearest feasible point), or the step (accepted
  or not) was shorter than ``xtol * (||x|| + xtol)``, i.e. no change representable at that
  precision improves the cost (Madsen et al.'s test), or an accepted step lowered the cost by less
  than ``ftol`` times the cost (MINPACK's relative-reduction test: on problems with a nonzero
  optimum, where LM converges only linearly, this ends the long tail of tiny improvements).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import struct

from dexjax.configs import check_positive_ints

ResidualFn = Callable[..., jnp.ndarray]
"""``r(x: [N], *args) -> [M]``: the residual of one problem."""

_MU_MAX = 1e20
_CHOLESKY_UNROLL_MAX = 16


@dataclasses.dataclass(frozen=True)
class LMConfig:
    """Settings of the Levenberg-Marquardt solver.

    Attributes:
        max_iters: iteration budget (one Jacobian evaluation and one linear solve each).
        tau: initial damping relative to the largest diagonal entry of J^T J.
        cost_tol: stop when ``0.5 ||r||^2 <= cost_tol`` (same units as the cost).
        gtol: stop when the inf-norm of the projected gradient is <= gtol.
        xtol: stop when a step h has ``||h|| <= xtol * (||x|| + xtol)``.
        ftol: stop when an accepted step lowers the cost by less than ``ftol * cost`` (0: off).
    """

    max_iters: int = 50
    tau: float = 1e-3
    cost_tol: float = 0.0
    gtol: float = 1e-10
    xtol: float = 1e-8
    ftol: float = 0.0

    def __post_init__(self):
        check_positive_ints(self, "max_iters")
        for name in ("tau", "cost_tol", "gtol", "xtol", "ftol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v >= 0 and not math.isnan(v)):
                raise ValueError(f"LMConfig.{name} is {v!r}; expected a number >= 0")
        if self.tau <= 0:
            raise ValueError(f"LMConfig.tau is {self.tau!r}; expected > 0")


@struct.dataclass
class LMResult:
    """The outcome of one solve (add leading axes under vmap).

    Attributes:
        x: [N] solution, inside the bounds.
        residual: [M] residual at x.
        cost: [] 0.5 * ||residual||^2.
        iterations: [] int32, iterations used.
        converged: [] bool, a stopping test (see the module docstring) was met within the budget.
    """

    x: jnp.ndarray
    residual: jnp.ndarray
    cost: jnp.ndarray
    iterations: jnp.ndarray
    converged: jnp.ndarray


@struct.dataclass
class LMState:
    """The state of one LM solve between iterations, in normal-equation form.

    Unknowns lie on the leading axis and any trailing axes are a batch (``[N, ...]``), so the
    step functions ``lm_start``, ``lm_propose`` and ``lm_update`` serve one problem (``solve``,
    vmapped by its callers) and structure-of-arrays batches alike (dexjax.retarget.sequence, where
    a trailing batch axis keeps every operation elementwise and vectorised).

    Attributes:
        x: [N, ...] accepted point, inside the bounds.
        cost: [...] 0.5 * ||r(x)||^2.
        grad: [N, ...] J^T r at x.
        jtj: [N, N, ...] J^T J at x.
        mu: [...] damping. nu: [...] damping growth factor.
        it: [...] int32, iterations done.
        converged: [...] bool, a stopping test (module docstring) is met.
        failed: [...] bool, the damping overflowed.
    """

    x: jnp.ndarray
    cost: jnp.ndarray
    grad: jnp.ndarray
    jtj: jnp.ndarray
    mu: jnp.ndarray
    nu: jnp.ndarray
    it: jnp.ndarray
    converged: jnp.ndarray
    failed: jnp.ndarray


def value_and_jacfwd(fn: ResidualFn, x: jnp.ndarray, *args) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Residual and forward-mode Jacobian in one pass.

    Args:
        fn: ``r(x, *args) -> [M]``.
        x: [N].

    Returns:
        (r [M], J [M, N]).
    """

    def push(t):
        return jax.jvp(lambda y: fn(y, *args), (x,), (t,))

    basis = jnp.eye(x.shape[0], dtype=x.dtype)
    r, jt = jax.vmap(push, out_axes=(None, 0))(basis)
    return r, jt.T


def spd_solve(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """Solve ``a x = b`` for a symmetric positive definite ``a`` [N, N, ...], ``b`` [N, ...].

    For N <= 16 the Cholesky factorisation and the two triangular solves are unrolled into scalar
    elementwise operations (fast and vmap-friendly for the tiny systems of IK), and trailing axes
    are a batch of systems; larger N uses ``jax.scipy.linalg.cho_solve`` (no batch axes).
    """
    n = a.shape[0]
    if n > _CHOLESKY_UNROLL_MAX:
        return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(a), b)
    low = [[None] * n for _ in range(n)]
    for j in range(n):
        d = a[j, j] - sum(low[j][k] * low[j][k] for k in range(j))
        low[j][j] = jnp.sqrt(jnp.maximum(d, jnp.finfo(a.dtype).tiny))
        for i in range(j + 1, n):
            low[i][j] = (a[i, j] - sum(low[i][k] * low[j][k] for k in range(j))) / low[j][j]
    y = [None] * n
    for i in range(n):
        y[i] = (b[i] - sum(low[i][k] * y[k] for k in range(i))) / low[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum(low[k][i] * x[k] for k in range(i + 1, n))) / low[i][i]
    return jnp.stack(x)


def projected_gradient(x, g, lower, upper) -> jnp.ndarray:
    """``x - clip(x - g, lower, upper)``: zero exactly at first-order optimal points of the box."""
    return x - jnp.clip(x - g, lower, upper)


def _free_mask(x, g, lower, upper) -> jnp.ndarray:
    """False where x sits on a bound and the descent direction -g points out of the box."""
    span = jnp.maximum(upper - lower, 1.0)
    eps = 1e-9 * span if x.dtype == jnp.float64 else 1e-6 * span
    at_low = (x <= lower + eps) & (g > 0)
    at_up = (x >= upper - eps) & (g < 0)
    return ~(at_low | at_up)


def _eye(n: int, like: jnp.ndarray) -> jnp.ndarray:
    """[N, N, 1, ...]: the identity with a singleton axis for each batch axis of ``like``."""
    return jnp.eye(n, dtype=like.dtype).reshape(n, n, *([1] * (like.ndim - 1)))


def _norm(v: jnp.ndarray) -> jnp.ndarray:
    """Euclidean norm over the leading axis: [N, ...] -> [...]."""
    return jnp.sqrt(jnp.sum(v * v, axis=0))


def _is_done(x, cost, grad, lower, upper, cfg: LMConfig) -> jnp.ndarray:
    pg = projected_gradient(x, grad, lower, upper)
    return (cost <= cfg.cost_tol) | (jnp.max(jnp.abs(pg), axis=0) <= cfg.gtol)


def lm_start(x, cost, grad, jtj, lower, upper, cfg: LMConfig) -> LMState:
    """The state before the first iteration, from the cost, J^T r and J^T J at the start x.

    Args:
        x: [N, ...] start inside the bounds. cost: [...]. grad: [N, ...]. jtj: [N, N, ...].
        lower, upper: [N, ...] (the shape of x). cfg: settings.

    Returns:
        LMState with Nielsen's initial damping ``tau * max(diag(J^T J))``; ``converged`` is set
        when the start already meets the cost or gradient test.
    """
    diag = jnp.stack([jtj[i, i] for i in range(x.shape[0])])
    mu = cfg.tau * jnp.maximum(jnp.max(diag, axis=0), jnp.finfo(x.dtype).tiny)
    return LMState(
        x=x,
        cost=cost,
        grad=grad,
        jtj=jtj,
        mu=mu,
        nu=jnp.full_like(mu, 2.0),
        it=jnp.zeros(mu.shape, jnp.int32),
        converged=_is_done(x, cost, grad, lower, upper, cfg),
        failed=jnp.zeros(mu.shape, bool),
    )


def lm_running(s: LMState, budget: int | jnp.ndarray) -> jnp.ndarray:
    """[...] bool: neither converged nor failed, and iterations left in the budget."""
    return (s.it < budget) & ~s.converged & ~s.failed


def lm_propose(s: LMState, lower, upper) -> jnp.ndarray:
    """The trial point of the next iteration: the damped Gauss-Newton step on the free variables,
    clipped into the box (module docstring). [N, ...]."""
    n = s.x.shape[0]
    free = _free_mask(s.x, s.grad, lower, upper).astype(s.x.dtype)
    eye = _eye(n, s.x)
    a = (s.jtj + s.mu * eye) * free[:, None] * free[None, :] + eye * (1.0 - free)[:, None]
    return jnp.clip(s.x + spd_solve(a, -s.grad * free), lower, upper)


def lm_update(
    s: LMState, x_new, cost_new, grad_new, jtj_new, lower, upper, cfg: LMConfig
) -> tuple[LMState, jnp.ndarray]:
    """Accept or reject the trial point ``x_new`` (``lm_propose``) given the cost, J^T r and
    J^T J there; update the damping and the stopping tests.

    Returns:
        (the new LMState, accept [...] bool). Callers that carry more (the residual, keypoints)
        select it with ``accept``.
    """
    h = x_new - s.x
    jtj_h = jnp.sum(s.jtj * h[None], axis=1)
    predicted = -(jnp.sum(s.grad * h, axis=0) + 0.5 * jnp.sum(h * jtj_h, axis=0))
    actual = s.cost - cost_new
    rho = actual / jnp.where(predicted > 0, predicted, 1.0)
    accept = (predicted > 0) & (rho > 0) & jnp.isfinite(cost_new)
    small_step = _norm(h) <= cfg.xtol * (_norm(s.x) + cfg.xtol)
    mu_acc = s.mu * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
    x = jnp.where(accept, x_new, s.x)
    cost = jnp.where(accept, cost_new, s.cost)
    grad = jnp.where(accept, grad_new, s.grad)
    mu = jnp.where(accept, mu_acc, s.mu * s.nu)
    small_gain = accept & (actual <= cfg.ftol * s.cost)
    done = _is_done(x, cost, grad, lower, upper, cfg) | small_step | small_gain
    new = LMState(
        x=x,
        cost=cost,
        grad=grad,
        jtj=jnp.where(accept, jtj_new, s.jtj),
        mu=mu,
        nu=jnp.where(accept, 2.0, 2.0 * s.nu),
        it=s.it + 1,
        converged=done,
        failed=mu > _MU_MAX,
    )
    return new, accept


def solve(
    residual_fn: ResidualFn,
    x0: jnp.ndarray,
    lower: jnp.ndarray,
    upper: jnp.ndarray,
    cfg: LMConfig = LMConfig(),
    *args,
    max_iters: int | jnp.ndarray | None = None,
    jac_fn: Callable[..., tuple[jnp.ndarray, jnp.ndarray]] | None = None,
) -> LMResult:
    """Minimise ``0.5 ||residual_fn(x, *args)||^2`` over the box ``lower <= x <= upper``.

    Args:
        residual_fn: ``r(x [N], *args) -> [M]``, differentiable in x (forward mode).
        x0: [N] initial guess (clipped into the box first).
        lower: [N] lower bounds (``-jnp.inf`` for none).
        upper: [N] upper bounds (``jnp.inf`` for none), ``upper >= lower``.
        cfg: solver settings (static).
        *args: extra arguments of the residual (traced: targets, weights, model parameters).
        max_iters: optional iteration budget overriding ``cfg.max_iters``; may be traced, so one
            compiled loop can serve solves with different budgets (cold and warm starts).
        jac_fn: optional ``(x, *args) -> (r [M], J [M, N])``, residual and Jacobian in one call
            (e.g. analytic); used instead of forward mode on ``residual_fn`` when given.

    Returns:
        LMResult. Call under ``jax.vmap`` for batches; ``jax.jit`` at the caller.
    """
    x0 = jnp.asarray(x0)
    dtype = x0.dtype if jnp.issubdtype(x0.dtype, jnp.floating) else jnp.float32
    x0 = x0.astype(dtype)
    lower = jnp.broadcast_to(jnp.asarray(lower, dtype), x0.shape)
    upper = jnp.broadcast_to(jnp.asarray(upper, dtype), x0.shape)
    x0 = jnp.clip(x0, lower, upper)

    if jac_fn is None:
        jac_fn = functools.partial(value_and_jacfwd, residual_fn)

    def normal_equations(r, jac):
        return 0.5 * jnp.sum(r * r), jac.T @ r, jac.T @ jac

    r0, j0 = jac_fn(x0, *args)
    state = lm_start(x0, *normal_equations(r0, j0), lower, upper, cfg)
    budget = cfg.max_iters if max_iters is None else max_iters

    def body(carry):
        s, r, _ = carry
        x_new = lm_propose(s, lower, upper)
        r_new, j_new = jac_fn(x_new, *args)
        s_new, accept = lm_update(s, x_new, *normal_equations(r_new, j_new), lower, upper, cfg)
        return s_new, jnp.where(accept, r_new, r), None

    state, r, _ = jax.lax.while_loop(
        lambda c: lm_running(c[0], budget), body, (state, r0, None)
    )
    return LMResult(
        x=state.x, residual=r, cost=state.cost, iterations=state.it, converged=state.converged
    )


def solve_multistart(
    residual_fn: ResidualFn,
    x0s: jnp.ndarray,
    lower: jnp.ndarray,
    upper: jnp.ndarray,
    cfg: LMConfig = LMConfig(),
    *args,
) -> LMResult:
    """Solve from S starts (vmapped) and return the lowest-cost solution.

    Args:
        x0s: [S, N] initial guesses. Other arguments as in ``solve`` (shared by all starts).

    Returns:
        LMResult of the best start (ties: the first); ``iterations`` is the largest over starts.
    """
    results = jax.vmap(lambda x0: solve(residual_fn, x0, lower, upper, cfg, *args))(x0s)
    cost = jnp.where(jnp.isfinite(results.cost), results.cost, jnp.inf)
    best = jnp.argmin(cost)
    pick = jax.tree.map(lambda a: a[best], results)
    return pick.replace(iterations=jnp.max(results.iterations))


def box_starts(lower: jnp.ndarray, upper: jnp.ndarray, num: int) -> jnp.ndarray:
    """``num`` deterministic starts spread over a finite box: its centre first, then the next
    points of Roberts' R_n low-discrepancy sequence ``frac(0.5 + k * alpha)``.

    Args:
        lower, upper: [N] finite bounds.
        num: S >= 1.

    Returns:
        [S, N] starts inside the box.
    """
    lower = jnp.asarray(lower)
    upper = jnp.asarray(upper)
    n = lower.shape[0]
    # Generalised golden ratio (Roberts 2018): phi_n is the root of x^(n+1) = x + 1.
    phi = 2.0
    for _ in range(30):
        phi = (1.0 + phi) ** (1.0 / (n + 1))
    alpha = jnp.asarray([phi ** -(i + 1) for i in range(n)], lower.dtype)
    k = jnp.arange(num, dtype=lower.dtype)[:, None]
    frac = jnp.mod(0.5 + k * alpha[None, :], 1.0)  # k = 0 is the centre
    return lower + frac * (upper - lower)
