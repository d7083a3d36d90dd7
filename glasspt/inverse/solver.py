"""Stochastic Gauss-Newton in optimistix's terms: a least-squares solver for an objective that
takes a fresh random draw at every step, built from optimistix's Newton descent and a
step-capping search of ours.

Why a solver of our own: optimistix's solvers evaluate ``fn(y, args)`` with the same ``args``
at every step and judge steps by comparing losses, which suits a deterministic objective. A fit's
residuals are a Monte Carlo render: each step should see new random numbers (so that successive
steps' errors are independent and average out), no loss comparison between two draws means
anything, and the answer is the mean of the late iterates, not the last one. So this solver

- passes its step count to ``fn`` (``args`` is an ``eqx.Module`` with an integer field ``step``,
  set to the step's index), so that ``fn`` can draw its seeds and pixels from it;
- accepts every step, of the length that :class:`StepCap` allows;
- averages: once at least ``burn_in`` steps are done and the last ``settle`` steps were all
  full (uncapped) Gauss-Newton steps, each step's target (where its Gauss-Newton step lands) is
  one of the ``average`` whose mean is the estimate, and the point moves to the running mean of
  the targets so far (step ``j`` of the averaging moves by ``1 / j`` of its step). The targets
  are independent estimates when the draws are, as with plain iterate averaging, but later
  steps render ever closer to the estimate: where the residuals bend (ior moves refracted
  edges across pixels), a point that scatters by one step's noise gives a mean residual that
  is not the residual at the mean, and that offset would bias the estimate. ``fn``'s aux of
  each averaged step (what an error estimate needs), stacked, is ``sol.stats["late_aux"]``;
- stops when ``average`` iterates are in (or at ``max_steps``, with ``sol.stats["late_steps"]``
  telling how many were).

Run it with ``optimistix.least_squares(fn, solver, y0, args, has_aux=True, max_steps=...)`` when
``fn`` draws its own random numbers in JAX. When the draw is made outside JAX (the fit's renders,
:mod:`glasspt.inverse.loop`), run it through the ``init``/``step``/``terminate``/``postprocess``
interface, each step's ``args`` holding the draw made at that step's ``y``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jax import Array


class StepCap(optx.AbstractSearch):
    """Accept every step, shortened so that no entry of ``y`` moves more than ``max_step``.

    The descent's full step is the Newton (Gauss-Newton) step -J^+ r; far from the solution, or
    with a noisy Jacobian, it can be huge. The search needs its length before the descent makes
    it, so it solves the same small least-squares problem (P unknowns) itself."""

    max_step: float
    linear_solver: lx.AbstractLinearSolver = lx.SVD()

    def init(self, y, f_info_struct):
        return jnp.array(1.0, y.dtype)  # of the step's own type, not weak: one compiled step from the first

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        newton = lx.linear_solve(f_eval_info.jac, f_eval_info.residual, self.linear_solver, throw=False).value
        biggest = jnp.max(jnp.abs(newton))
        size = jnp.where(biggest > self.max_step, self.max_step / jnp.maximum(biggest, 1e-30), 1.0)
        return size, jnp.array(True), optx.RESULTS.successful, size


class _State(eqx.Module):
    step: Array
    y_eval: Array
    descent_state: Any
    search_state: Any
    late_aux: Any
    y_sum: Array
    yy_sum: Array
    n_late: Array
    full_run: Array


class StochasticGaussNewton(optx.AbstractLeastSquaresSolver):
    """Gauss-Newton with fresh draws, the estimate the mean of ``average`` late iterates (see the
    module docstring). A step's length (1: a full Gauss-Newton step; less: capped) is its
    state's ``search_state``."""

    # The ignores on these four: mypy places the inherited AbstractVars (rtol, atol, norm, given
    # defaults below) first, so they seem to follow defaults; equinox drops AbstractVars, they do not
    average: int  # type: ignore[misc]
    burn_in: int  # type: ignore[misc]
    settle: int  # type: ignore[misc]
    search: StepCap  # type: ignore[misc]
    descent: optx.NewtonDescent = optx.NewtonDescent(linear_solver=lx.SVD())
    rtol: float = 0.0
    atol: float = 0.0
    norm: Callable = optx.max_norm

    def _linearise(self, fn, y, args, step):
        args = eqx.tree_at(lambda a: a.step, args, step)
        f, lin, aux = jax.linearize(lambda _y: fn(_y, args), y, has_aux=True)
        jac = lx.FunctionLinearOperator(lin, jax.eval_shape(lambda: y))
        return optx.FunctionInfo.ResidualJac(f, jac), aux

    def init(self, fn, y, args, options, f_struct, aux_struct, tags):
        f_info_struct, _ = eqx.filter_eval_shape(self._linearise, fn, y, args, jnp.int32(0))
        zeros = lambda s: jnp.zeros((self.average,) + s.shape, s.dtype)  # noqa: E731
        return _State(step=jnp.int32(0), y_eval=y, descent_state=self.descent.init(y, f_info_struct),
                      search_state=self.search.init(y, f_info_struct),
                      late_aux=jax.tree_util.tree_map(zeros, aux_struct),
                      y_sum=jnp.zeros_like(y), yy_sum=jnp.zeros((y.size, y.size), y.dtype),
                      n_late=jnp.int32(0), full_run=jnp.int32(0))

    def step(self, fn, y, args, options, state, tags):
        f_info, aux = self._linearise(fn, state.y_eval, args, state.step)
        size, _, _, search_state = self.search.step(state.step == 0, state.y_eval, state.y_eval, f_info, f_info,
                                                    state.search_state)
        descent_state = self.descent.query(state.y_eval, f_info, state.descent_state)
        move, _ = self.descent.step(size, descent_state)
        target = state.y_eval + move
        full_run = jnp.where(size >= 1.0, state.full_run + 1, 0)
        late = (state.n_late > 0) | ((state.step + 1 >= self.burn_in) & (full_run >= self.settle))
        y_new = state.y_eval + jnp.where(late, 1.0 / (state.n_late + 1).astype(move.dtype), 1.0) * move
        keep = lambda s, a: s + jnp.where(late, a, jnp.zeros_like(a))  # noqa: E731
        slot = jnp.minimum(state.n_late, self.average - 1)
        stack = lambda s, a: jnp.where(late, s.at[slot].set(a), s)  # noqa: E731
        new_state = _State(step=state.step + 1, y_eval=y_new, descent_state=descent_state,
                           search_state=search_state,
                           late_aux=jax.tree_util.tree_map(stack, state.late_aux, aux),
                           y_sum=keep(state.y_sum, target), yy_sum=keep(state.yy_sum, jnp.outer(target, target)),
                           n_late=state.n_late + late.astype(jnp.int32), full_run=full_run)
        return y_new, new_state, aux

    def terminate(self, fn, y, args, options, state, tags):
        return state.n_late >= self.average, optx.RESULTS.successful

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        n = jnp.maximum(state.n_late, 1)
        mean = jnp.where(state.n_late > 0, state.y_sum / n, y)  # never settled: the last point
        spread = (state.yy_sum / n - jnp.outer(mean, mean)) * n / jnp.maximum(n - 1, 1)  # sample covariance
        # mean: the running mean the point moved to (the last y), from the sums; spread: the
        # targets' sample covariance (render noise; its mean's is spread / n).
        stats = {"late_steps": state.n_late, "late_mean": mean, "late_cov": spread, "late_aux": state.late_aux,
                 "last": y}
        return mean, aux, stats
