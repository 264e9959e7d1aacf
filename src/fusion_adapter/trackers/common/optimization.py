"""Gauss-Newton and conjugate-gradient least squares over lists of tensors, for the trackers' online models.

A problem is a plain callable ``residuals(params) -> list[Tensor]`` whose outputs are the *weighted* residuals,
regularisation terms included (a sample weight ``w`` enters as ``sqrt(w) * (score - label)``, a ridge term
``lambda * |x|^2`` as ``sqrt(lambda) * x``); the solvers minimise ``0.5 * sum_i |r_i(params)|^2``. Parameter sets,
residuals and search directions are ``list[Tensor]`` handled by two helpers, :func:`inner` and :func:`axpy`.

Each run linearises the residuals once per outer step with autograd and solves the normal equations
``J^T J dx = -J^T r`` by (optionally preconditioned) conjugate gradient, without ever forming ``J``: one backward
pass with ``create_graph=True`` builds ``g -> J^T g`` as a graph that is linear in a dummy output-space vector
``g``; differentiating that graph again with respect to ``g`` gives ``v -> J v`` (the double-backward trick), and
one more backward through the residual graph gives ``J^T (J v)``. The step ``dx`` is accumulated during CG and
added to the caller's tensors, in place, after CG, so the graph saved for the linearisation is never invalidated.

:class:`ConjugateGradient` performs a single linearisation per ``run`` (exact for a problem whose residuals are
affine in the parameters, e.g. a correlation filter on fixed features; one Gauss-Newton step otherwise).
:class:`GaussNewtonCG` repeats linearise-and-solve ``num_gn_iter`` times. Both keep the CG search direction between
runs when ``direction_forget_factor > 0`` (the previous direction is kept with its conjugation coefficient scaled
by the factor), so per-frame updates of a slowly changing problem continue the previous solve instead of starting
over from steepest descent.

The inner loop never copies a value to the host unless ``tol > 0``: step sizes that would divide by zero are
replaced by zero on the device, and losses are recorded as 0-dim tensors. Run the solvers outside
``torch.inference_mode`` (``torch.no_grad`` is fine: they enable gradients themselves), since tensors created in
inference mode cannot take part in autograd.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from ...errors import FusionAdapterError

__all__ = ["ConjugateGradient", "GaussNewtonCG", "Preconditioner", "ResidualFn", "axpy", "inner"]

ResidualFn = Callable[[list[Tensor]], Sequence[Tensor] | Tensor]
"""``residuals(params) -> weighted residuals``; the loss is half their summed squares."""

Preconditioner = Callable[[list[Tensor]], list[Tensor]]
"""Applies ``M^-1`` (symmetric positive definite, approximating ``(J^T J)^-1``) to a parameter-space list."""


def inner(a: Sequence[Tensor], b: Sequence[Tensor]) -> Tensor:
    """Euclidean inner product of two tensor lists (the sum over all elements), as a 0-dim tensor."""
    if len(a) != len(b):
        raise FusionAdapterError(f"tensor lists differ in length: {len(a)} vs {len(b)}")
    total = None
    for x, y in zip(a, b):
        term = torch.sum(x * y)
        total = term if total is None else total + term
    if total is None:
        raise FusionAdapterError("inner product of empty tensor lists")
    return total


def axpy(alpha: Tensor | float, x: Sequence[Tensor], y: Sequence[Tensor]) -> list[Tensor]:
    """``y + alpha * x`` elementwise over two tensor lists (new tensors; neither input is modified)."""
    if len(x) != len(y):
        raise FusionAdapterError(f"tensor lists differ in length: {len(x)} vs {len(y)}")
    return [yi + alpha * xi for xi, yi in zip(x, y)]


def _as_list(residuals: Sequence[Tensor] | Tensor) -> list[Tensor]:
    if isinstance(residuals, Tensor):
        return [residuals]
    out = list(residuals)
    if not out:
        raise FusionAdapterError("the residual function returned no tensors")
    return out


def _zeros_for_none(grads: Sequence[Tensor | None], like: Sequence[Tensor]) -> list[Tensor]:
    return [torch.zeros_like(t) if g is None else g for g, t in zip(grads, like)]


class _Linearisation:
    """The residuals, their gradient ``J^T r`` and the products ``J v`` / ``J^T u`` at one point."""

    def __init__(self, residuals: ResidualFn, params: Sequence[Tensor]) -> None:
        self.x = [p.detach().requires_grad_(True) for p in params]
        with torch.enable_grad():
            self.r = _as_list(residuals(self.x))
            if not any(r.requires_grad for r in self.r):
                raise FusionAdapterError("no residual depends on the parameters")
            # g holds the residual values, so J^T g evaluated now is the gradient J^T r; the graph stays linear in g.
            self.g = [r.detach().requires_grad_(True) for r in self.r]
            live = [i for i, r in enumerate(self.r) if r.requires_grad]
            self._r_live = [self.r[i] for i in live]
            jtg = torch.autograd.grad(self._r_live, self.x, [self.g[i] for i in live], create_graph=True,
                                      allow_unused=True)
        self.r0 = [r.detach() for r in self.r]
        self.gradient = [torch.zeros_like(x) if t is None else t.detach() for t, x in zip(jtg, self.x)]
        self._live = live
        self._jtg = [t for t in jtg if t is not None and t.requires_grad]
        self._jtg_index = [i for i, t in enumerate(jtg) if t is not None and t.requires_grad]
        self.loss = 0.5 * inner(self.r0, self.r0)

    def jvp(self, v: Sequence[Tensor]) -> list[Tensor]:
        """``J v`` (output space) by differentiating ``J^T g`` with respect to ``g``."""
        if not self._jtg:
            return [torch.zeros_like(r) for r in self.r0]
        jv = torch.autograd.grad(self._jtg, self.g, [v[i] for i in self._jtg_index], retain_graph=True,
                                 allow_unused=True)
        return _zeros_for_none(jv, self.r0)

    def vjp(self, u: Sequence[Tensor]) -> list[Tensor]:
        """``J^T u`` (parameter space) by one backward pass through the residual graph."""
        jtu = torch.autograd.grad(self._r_live, self.x, [u[i] for i in self._live], retain_graph=True,
                                  allow_unused=True)
        return _zeros_for_none(jtu, self.x)


class _CGSolver:
    """Shared state and inner loop of the two solvers (search direction kept between runs)."""

    def __init__(self, residuals: ResidualFn, params: Sequence[Tensor], *, fletcher_reeves: bool = True,
                 standard_alpha: bool = True, direction_forget_factor: float = 0.0, tol: float = 0.0,
                 preconditioner: Preconditioner | None = None) -> None:
        """Options: Fletcher-Reeves (else Polak-Ribiere, clamped at 0) conjugation; the standard CG step
        ``<r, z> / <p, Ap>`` (else the exact line search ``<p, r> / <p, Ap>``); the forget factor for the kept
        direction (0: restart every run); a relative tolerance on ``|J^T r|`` (0: always run every iteration)."""
        params = list(params)
        if not params:
            raise FusionAdapterError("params must hold at least one tensor")
        for p in params:
            if not isinstance(p, Tensor) or not p.is_floating_point():
                raise TypeError("params must be floating-point tensors")
        if direction_forget_factor < 0:
            raise FusionAdapterError(f"direction_forget_factor must be >= 0, got {direction_forget_factor}")
        if tol < 0:
            raise FusionAdapterError(f"tol must be >= 0, got {tol}")
        self.residuals = residuals
        self.params = params
        self.fletcher_reeves = fletcher_reeves
        self.standard_alpha = standard_alpha
        self.direction_forget_factor = float(direction_forget_factor)
        self.tol = float(tol)
        self.preconditioner = preconditioner
        self.losses: Tensor = torch.empty(0)
        self.cg_losses: Tensor = torch.empty(0)  # GaussNewtonCG: the model loss around each CG step of the latest run
        self.cg_iterations = 0  # CG iterations done by the latest run (fewer than asked when tol stopped it)
        self.reset_state()

    def reset_state(self) -> None:
        """Forget the kept search direction: the next CG iteration starts from (preconditioned) steepest descent."""
        self._p: list[Tensor] | None = None
        self._rho: Tensor | None = None
        self._r_prev: list[Tensor] | None = None

    def _start_run(self) -> None:
        if self.direction_forget_factor == 0.0:
            self.reset_state()
        elif self._p is not None:
            if [p.shape for p in self._p] != [x.shape for x in self.params]:
                self.reset_state()
            else:
                # Scaling the old rho by 1/f multiplies the next conjugation coefficient beta by f.
                self._rho = self._rho / self.direction_forget_factor

    def _precondition(self, r: list[Tensor]) -> list[Tensor]:
        return r if self.preconditioner is None else list(self.preconditioner(r))

    def _solve(self, lin: _Linearisation, num_cg_iter: int) -> tuple[list[Tensor], list[Tensor], int]:
        """CG on ``J^T J dx = -J^T r`` from ``dx = 0``; returns dx, the model loss per iteration, iterations done."""
        r = [-g for g in lin.gradient]  # residual of the normal equations at dx = 0
        dx = [torch.zeros_like(x) for x in lin.x]
        model = list(lin.r0)  # r0 + J dx: the linearised residuals, exact for affine problems
        losses = [lin.loss]
        threshold = self.tol * torch.sqrt(inner(r, r)).item() if self.tol > 0 else 0.0
        done = 0
        for _ in range(num_cg_iter):
            z = self._precondition(r)
            rho = inner(r, z)
            if self._p is None or self._rho is None:
                p = z
            else:
                num = rho if self.fletcher_reeves else rho - inner(self._r_prev, z)
                beta = torch.where(self._rho > 0, num / self._rho, torch.zeros_like(rho)).clamp_min(0)
                p = axpy(beta, self._p, z)
            jp = lin.jvp(p)
            ap = lin.vjp(jp)
            p_ap = inner(jp, jp)  # = <p, J^T J p>, nonnegative by construction
            num = rho if self.standard_alpha else inner(p, r)
            alpha = torch.where(p_ap > 0, num / p_ap, torch.zeros_like(p_ap))
            dx = axpy(alpha, p, dx)
            model = axpy(alpha, jp, model)
            losses.append(0.5 * inner(model, model))
            self._r_prev = r
            r = axpy(-alpha, ap, r)
            self._p, self._rho = [t.detach() for t in p], rho.detach()
            done += 1
            if self.tol > 0 and torch.sqrt(inner(r, r)).item() <= threshold:
                break
        return dx, losses, done

    def _apply(self, dx: Sequence[Tensor]) -> None:
        with torch.no_grad():
            for p, d in zip(self.params, dx):
                p.add_(d.to(p.dtype))

    def loss(self) -> Tensor:
        """The current loss ``0.5 * |r(params)|^2`` (a 0-dim tensor, no gradient)."""
        with torch.no_grad():
            res = _as_list(self.residuals(self.params))
            return 0.5 * inner(res, res)


class ConjugateGradient(_CGSolver):
    """CG on the normal equations of a problem linearised once per run: the per-frame filter update.

    ``params`` are the caller's tensors and are updated in place. For residuals affine in the parameters one run
    of ``n`` iterations (``n`` = number of unknowns) solves the problem exactly in exact arithmetic.
    """

    def run(self, num_cg_iter: int) -> Tensor:
        """Take ``num_cg_iter`` CG steps from the current parameters; returns (and keeps in ``losses``) the loss
        before and after each step (the linearised model's loss, exact for affine residuals)."""
        if num_cg_iter < 0:
            raise FusionAdapterError(f"num_cg_iter must be >= 0, got {num_cg_iter}")
        self._start_run()
        lin = _Linearisation(self.residuals, self.params)
        dx, losses, self.cg_iterations = self._solve(lin, num_cg_iter)
        del lin
        self._apply(dx)
        self.losses = torch.stack([loss.detach() for loss in losses])
        return self.losses


class GaussNewtonCG(_CGSolver):
    """Gauss-Newton for nonlinear least squares, each normal-equation system solved approximately by CG.

    ``params`` are the caller's tensors and are updated in place (e.g. ATOM's filter and projection matrix).
    """

    def run(self, num_cg_iter: int, num_gn_iter: int = 1) -> Tensor:
        """``num_gn_iter`` linearisations of ``num_cg_iter`` CG steps each; returns (and keeps in ``losses``) the
        true loss at every linearisation point and after the last step (``num_gn_iter + 1`` values).

        ``cg_losses`` keeps the linearised model's loss before/after each CG step, concatenated over the outer steps.
        """
        if num_cg_iter < 0 or num_gn_iter < 0:
            raise FusionAdapterError(f"iteration counts must be >= 0, got {num_cg_iter}, {num_gn_iter}")
        losses: list[Tensor] = []
        cg_losses: list[Tensor] = []
        self.cg_iterations = 0
        for _ in range(num_gn_iter):
            self._start_run()
            lin = _Linearisation(self.residuals, self.params)
            losses.append(lin.loss.detach())
            dx, inner_losses, done = self._solve(lin, num_cg_iter)
            del lin
            self._apply(dx)
            cg_losses.extend(loss.detach() for loss in inner_losses)
            self.cg_iterations += done
        losses.append(self.loss().detach())
        self.losses = torch.stack(losses)
        self.cg_losses = torch.stack(cg_losses) if cg_losses else torch.empty(0)
        return self.losses
