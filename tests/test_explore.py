"""The readings of the bound (30), the bound on the noise's scale, the variance-randdir ablation."""

from __future__ import annotations

import math

import pytest
import torch

from torch_mpcrl.explore import EXPLORERS, VarianceExploration, gaussian, gaussian_steps, make_explorer, saturate
from torch_mpcrl.idw import IDWVariance

DT = torch.float64
G = torch.tensor([[3.0, -4.0, 0.5], [0.1, 0.2, -0.1]], dtype=DT)  # row 0 exceeds the bound 1, row 1 does not


def test_each_saturation_reading_against_a_hand_computation():
    comp = torch.tensor([[1.0, -1.0, 0.5], [0.1, 0.2, -0.1]], dtype=DT)
    norm0 = math.sqrt(9 + 16 + 0.25)
    torch.testing.assert_close(saturate(G, 1.0, "componentwise"), comp, rtol=0, atol=0)
    torch.testing.assert_close(saturate(G, 1.0, "norm")[0], torch.tensor([3, -4, 0.5], dtype=DT) / norm0)
    torch.testing.assert_close(saturate(G, 1.0, "max")[0], torch.tensor([0.75, -1.0, 0.125], dtype=DT))
    for reading in ("norm", "max"):  # within the bound nothing changes
        assert torch.equal(saturate(G, 1.0, reading)[1], G[1])
    assert torch.equal(saturate(torch.zeros(1, 3, dtype=DT), 1.0, "norm"), torch.zeros(1, 3, dtype=DT))
    with pytest.raises(ValueError, match="saturation"):
        saturate(G, 1.0, "sign")


def test_the_bound_is_on_the_noise_scale_when_normalised():
    scale = torch.tensor([10.0, 1.0, 0.1], dtype=DT)
    # componentwise: |g_i| <= bound * scale_i
    torch.testing.assert_close(saturate(G, 1.0, "componentwise", scale)[0], torch.tensor([3.0, -1.0, 0.1], dtype=DT))
    # norm: g / scale = (0.3, -4, 5) has length sqrt(41.09), scaled back
    u = torch.tensor([0.3, -4.0, 5.0], dtype=DT)
    torch.testing.assert_close(saturate(G, 1.0, "norm", scale)[0], u / u.norm() * scale)
    torch.testing.assert_close(saturate(G, 1.0, "max", scale)[0], u / 5.0 * scale)


class _Fixed(VarianceExploration):
    """A variance explorer whose gradient of r^2 is given."""

    def __init__(self, grad, **kw):
        super().__init__(value=None, datasets=[], **kw)
        self.grad = grad

    def variance_gradient(self, theta, state):
        return self.grad.clone()


@pytest.mark.parametrize("saturation", ["componentwise", "norm", "max"])
def test_explorer_applies_the_reading_on_the_noise_scale(saturation):
    scale = torch.tensor([10.0, 1.0, 0.1], dtype=DT)
    sigma, theta = 0.5, torch.zeros(2, 3, dtype=DT)
    ex = _Fixed(G, sigma=sigma, scale=scale, saturation=saturation)
    gens = [torch.Generator().manual_seed(i) for i in (1, 2)]
    theta_bar = ex.perturb(theta, torch.zeros(2, 2, dtype=DT), gens, 0)
    ref = [torch.Generator().manual_seed(i) for i in (1, 2)]
    zeta = torch.stack([sigma * torch.randn(3, generator=g, dtype=DT) for g in ref]) * scale
    expected = saturate(G, 2 * sigma, saturation, scale)
    torch.testing.assert_close(ex.last_gradient, expected)
    torch.testing.assert_close(theta_bar, expected + 0.5 * zeta)
    absolute = _Fixed(G, sigma=sigma, saturation=saturation)
    absolute.perturb(theta, theta[:, :2], gens, 0)
    torch.testing.assert_close(absolute.last_gradient, saturate(G, 2 * sigma, saturation))
    assert not torch.allclose(absolute.last_gradient, expected)


def _real_explorers(name_a, name_b, saturation, scale):
    """Two explorers on the same IDW data set and a smooth value function."""
    gen = torch.Generator().manual_seed(0)
    ds = IDWVariance(-torch.ones(5, dtype=DT), torch.ones(5, dtype=DT))
    ds.add(0.5 * torch.randn(30, 5, generator=gen, dtype=DT), torch.rand(30, generator=gen, dtype=DT))

    def value(s, th):
        return (th**2).sum(1) * 3.0 + (s * th[:, :2]).sum(1)

    return [
        make_explorer(n, 0.05, value=value, datasets=[ds], scale=scale, saturation=saturation) for n in (name_a, name_b)
    ]


@pytest.mark.parametrize("saturation", ["componentwise", "norm", "max"])
@pytest.mark.parametrize("normalised", [False, True])
def test_randdir_has_the_variance_explorers_length_in_a_random_direction(saturation, normalised):
    scale = torch.tensor([1.0, 2.0, 0.5], dtype=DT) if normalised else None
    var, rand = _real_explorers("variance", "variance-randdir", saturation, scale)
    assert rand.name == "variance-randdir" and "variance-randdir" in EXPLORERS
    theta = torch.tensor([[0.3, -0.2, 0.1]], dtype=DT)
    state = torch.tensor([[0.1, 0.4]], dtype=DT)
    var.perturb(theta, state, [torch.Generator().manual_seed(5)], 0)
    rand.perturb(theta, state, [torch.Generator().manual_seed(5)], 0)
    gv, gr = var.last_gradient, rand.last_gradient
    s = torch.ones(3, dtype=DT) if scale is None else scale
    assert float((gv / s).norm()) > 0
    torch.testing.assert_close((gr / s).norm(dim=1), (gv / s).norm(dim=1), rtol=1e-12, atol=0)
    cos = float((gr * gv).sum() / (gr.norm() * gv.norm()))
    assert abs(cos) < 0.999  # not the gradient's direction
    again = _real_explorers("variance-randdir", "variance-randdir", saturation, scale)[0]
    again.perturb(theta, state, [torch.Generator().manual_seed(5)], 0)
    assert torch.equal(again.last_gradient, gr)  # drawn from the agent's generator
    other = _real_explorers("variance-randdir", "variance-randdir", saturation, scale)[0]
    other.perturb(theta, state, [torch.Generator().manual_seed(6)], 0)
    assert not torch.allclose(other.last_gradient, gr)


def test_randdir_directions_are_uniform_on_the_sphere():
    ex = _Fixed(torch.full((1, 3), 10.0, dtype=DT), sigma=0.5, direction="random", saturation="norm")
    gen = torch.Generator().manual_seed(0)
    dirs = torch.cat([ex.gradient_term(torch.zeros(1, 3, dtype=DT), None, [gen]) for _ in range(4000)])
    torch.testing.assert_close(dirs.norm(dim=1), torch.ones(4000, dtype=DT))  # length 2 sigma = 1
    assert float(dirs.mean(0).abs().max()) < 0.05  # no preferred direction
    torch.testing.assert_close(dirs.T @ dirs / 4000, torch.eye(3, dtype=DT) / 3, rtol=0, atol=0.03)


def test_bad_explorer_settings_are_refused():
    with pytest.raises(ValueError, match="saturation"):
        make_explorer("variance", 0.1, saturation="sign")
    with pytest.raises(ValueError, match="direction"):
        VarianceExploration(0.1, None, [], direction="sideways")


@pytest.mark.parametrize("shape", [(1,), (2,), (4,), (16,), (3, 7)])
def test_normals_drawn_for_a_batch_equal_the_step_by_step_draws(shape):
    """The trainer draws a batch's action noise at its first step (gaussian_steps); the numbers,
    and where each generator is left, must be those of one gaussian call per step."""
    steps, like = 37, torch.zeros(1, dtype=DT)
    ahead = [torch.Generator().manual_seed(s) for s in (1, 2)]
    stepwise = [torch.Generator().manual_seed(s) for s in (1, 2)]
    drawn = gaussian_steps(steps, shape, ahead, like)
    one_by_one = torch.stack([gaussian(shape, stepwise, like) for _ in range(steps)], 1)
    assert drawn.shape == (2, steps, *shape)
    assert torch.equal(drawn, one_by_one)
    assert torch.equal(gaussian(shape, ahead, like), gaussian(shape, stepwise, like))  # same state after
