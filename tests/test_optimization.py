"""Gauss-Newton / conjugate-gradient solvers of trackers.common: linear and nonlinear least squares, warm starts."""

from __future__ import annotations

import pytest
import torch

from fusion_adapter.trackers.common import ConjugateGradient, GaussNewtonCG, axpy, inner

SHAPES = [(3, 2), (6,)]  # two parameter tensors of different shapes, 12 unknowns
N_UNKNOWNS = 12


def linear_problem(seed: int = 0, reg: float = 0.3):
    """Residuals [A x - b, sqrt(reg) * x2] over x = (x1, x2) flattened; returns (residuals, params, solution)."""
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(30, N_UNKNOWNS, generator=g, dtype=torch.float64)
    b = torch.randn(30, generator=g, dtype=torch.float64)

    def residuals(params):
        x = torch.cat([p.reshape(-1) for p in params])
        return [a @ x - b, reg ** 0.5 * params[1]]  # the ridge term leaves x1 out: an unused-parameter path

    # The same problem as one stacked system, solved directly.
    ridge = torch.zeros(6, N_UNKNOWNS, dtype=torch.float64)
    ridge[:, 6:] = reg ** 0.5 * torch.eye(6, dtype=torch.float64)
    a_all = torch.cat([a, ridge])
    b_all = torch.cat([b, torch.zeros(6, dtype=torch.float64)])
    solution = torch.linalg.lstsq(a_all, b_all[:, None]).solution[:, 0]
    params = [torch.zeros(s, dtype=torch.float64) for s in SHAPES]
    return residuals, params, solution


def flat(params):
    return torch.cat([p.reshape(-1) for p in params])


def test_helpers():
    a = [torch.tensor([1.0, 2.0]), torch.tensor([[3.0]])]
    b = [torch.tensor([4.0, 5.0]), torch.tensor([[6.0]])]
    assert inner(a, b).item() == 32.0
    out = axpy(2.0, a, b)
    assert torch.equal(out[0], torch.tensor([6.0, 9.0])) and torch.equal(out[1], torch.tensor([[12.0]]))


@pytest.mark.parametrize("fletcher_reeves", [True, False])
@pytest.mark.parametrize("standard_alpha", [True, False])
def test_cg_solves_linear_least_squares_in_n_iterations(fletcher_reeves, standard_alpha):
    residuals, params, solution = linear_problem()
    originals = [p for p in params]
    cg = ConjugateGradient(residuals, params, fletcher_reeves=fletcher_reeves, standard_alpha=standard_alpha)
    cg.run(N_UNKNOWNS)
    assert all(p is q for p, q in zip(cg.params, originals))  # the caller's tensors, updated in place
    assert params[0].shape == SHAPES[0] and params[1].shape == SHAPES[1]
    torch.testing.assert_close(flat(params), solution, rtol=1e-9, atol=1e-9)


def test_linear_loss_history_is_recorded_and_monotone():
    residuals, params, solution = linear_problem(seed=1)
    cg = ConjugateGradient(residuals, params)
    initial = cg.loss()
    losses = cg.run(N_UNKNOWNS)
    assert losses.shape == (N_UNKNOWNS + 1,) and torch.equal(losses, cg.losses)
    torch.testing.assert_close(losses[0], initial)
    assert torch.all(losses[1:] <= losses[:-1] + 1e-12) and losses[-1] < losses[0]
    # The recorded (model) loss of an affine problem is the true loss at the new parameters.
    torch.testing.assert_close(losses[-1], cg.loss(), rtol=1e-10, atol=1e-12)
    optimum = [solution[:6].reshape(3, 2), solution[6:]]
    torch.testing.assert_close(losses[-1], 0.5 * inner(residuals(optimum), residuals(optimum)))


def test_tolerance_stops_early():
    residuals, params, solution = linear_problem(seed=2)
    cg = ConjugateGradient(residuals, params, tol=1e-8)
    losses = cg.run(100)
    assert cg.cg_iterations <= N_UNKNOWNS + 1 and losses.numel() == cg.cg_iterations + 1
    torch.testing.assert_close(flat(params), solution, rtol=1e-7, atol=1e-7)


def test_warm_start_continues_cg_across_runs():
    # One CG iteration per call with the direction kept (factor 1) is plain CG spread over calls: n calls solve it.
    residuals, params, solution = linear_problem(seed=3)
    cg = ConjugateGradient(residuals, params, direction_forget_factor=1.0, fletcher_reeves=False)
    finals = []
    for _ in range(N_UNKNOWNS):
        finals.append(cg.run(1)[-1])
    finals = torch.stack(finals)
    assert torch.all(finals[1:] <= finals[:-1] + 1e-12)
    torch.testing.assert_close(flat(params), solution, rtol=1e-8, atol=1e-8)

    # Restarting every call (factor 0) is steepest descent: still decreasing, but far from solved after n calls.
    residuals, cold, _ = linear_problem(seed=3)
    sd = ConjugateGradient(residuals, cold, direction_forget_factor=0.0)
    cold_finals = torch.stack([sd.run(1)[-1] for _ in range(N_UNKNOWNS)])
    assert torch.all(cold_finals[1:] <= cold_finals[:-1] + 1e-12)
    assert cold_finals[-1] > finals[-1] + 1e-6


def test_warm_start_tracks_a_changing_problem():
    # Tracking-like use: the data drift a little between short updates; keeping the (damped) direction makes each
    # update continue the previous solve, so the loss keeps falling, and faster than restarting every update.
    def finals(forget: float) -> list[float]:
        g = torch.Generator().manual_seed(4)
        a = torch.randn(40, 8, generator=g, dtype=torch.float64)
        x_true = torch.randn(8, generator=g, dtype=torch.float64)
        state = {}
        params = [torch.zeros(8, dtype=torch.float64)]
        cg = ConjugateGradient(lambda p: [a @ p[0] - state["b"]], params, direction_forget_factor=forget,
                               fletcher_reeves=False)
        out = []
        for k in range(6):
            state["b"] = a @ (x_true + 1e-6 * k)
            out.append(cg.run(2)[-1].item())
        return out

    warm, cold = finals(0.8), finals(0.0)
    assert all(later < earlier for earlier, later in zip(warm, warm[1:]))
    assert warm[-1] < 1e-9 * warm[0]
    assert warm[-1] < 1e-3 * cold[-1]


def test_gauss_newton_rosenbrock():
    # Rosenbrock as residuals r = (10 (y - x^2), 1 - x): the zero-residual minimum is (1, 1).
    params = [torch.tensor([-1.2], dtype=torch.float64), torch.tensor([1.0], dtype=torch.float64)]

    def residuals(p):
        x, y = p
        return [10 * (y - x ** 2), 1 - x]

    gn = GaussNewtonCG(residuals, params)
    losses = gn.run(num_cg_iter=2, num_gn_iter=6)
    assert losses.shape == (7,)
    assert gn.cg_losses.shape == (6 * 3,)
    torch.testing.assert_close(torch.cat(params), torch.ones(2, dtype=torch.float64), rtol=0, atol=1e-10)
    assert losses[-1] < 1e-20


def test_gauss_newton_exponential_fit_inside_no_grad():
    # Fit a * exp(b * t) to noise-free data, called under no_grad as a tracker would; params are two tensors.
    t = torch.linspace(0, 2, 25, dtype=torch.float64)
    data = 2.0 * torch.exp(-1.5 * t)
    params = [torch.tensor(1.0, dtype=torch.float64), torch.tensor(-0.5, dtype=torch.float64)]
    gn = GaussNewtonCG(lambda p: p[0] * torch.exp(p[1] * t) - data, params, fletcher_reeves=False)
    with torch.no_grad():
        losses = gn.run(num_cg_iter=2, num_gn_iter=10)
    assert torch.all(losses[1:] <= losses[:-1])
    torch.testing.assert_close(params[0], torch.tensor(2.0, dtype=torch.float64), rtol=0, atol=1e-8)
    torch.testing.assert_close(params[1], torch.tensor(-1.5, dtype=torch.float64), rtol=0, atol=1e-8)


def test_factorized_filter_problem_float32():
    # The ATOM shape of problem: a 1x1 projection followed by a small filter, ridge-regularised, jointly by GN,
    # then per-frame CG on the filter alone with the projection fixed.
    g = torch.Generator().manual_seed(5)
    feats = torch.randn(6, 8, 9, 9, generator=g)
    labels = torch.randn(6, 1, 9, 9, generator=g) * 0.1
    proj = torch.randn(4, 8, 1, 1, generator=g) * 0.1
    filt = torch.zeros(1, 4, 3, 3)
    sqrt_w = torch.full((6, 1, 1, 1), 6 ** -0.5)

    def joint(p):
        f, m = p
        scores = torch.nn.functional.conv2d(torch.nn.functional.conv2d(feats, m), f, padding=1)
        return [sqrt_w * (scores - labels), 0.1 * f, 0.1 * m]

    gn = GaussNewtonCG(joint, [filt, proj], fletcher_reeves=False)
    losses = gn.run(num_cg_iter=10, num_gn_iter=3)
    assert losses[-1] < losses[0]
    assert filt.abs().sum() > 0  # the caller's filter was written in place

    x = torch.nn.functional.conv2d(feats, proj)
    cg = ConjugateGradient(lambda p: [sqrt_w * (torch.nn.functional.conv2d(x, p[0], padding=1) - labels), 0.1 * p[0]],
                           [filt], fletcher_reeves=False, direction_forget_factor=0.5)
    first = cg.run(5)
    second = cg.run(5)
    assert first[-1] <= first[0] and second[-1] <= first[-1] + 1e-7
