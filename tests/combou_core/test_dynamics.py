"""The probabilistic ensemble (dynamics / reward model) and its batched building blocks."""

from __future__ import annotations

import ast
import inspect
import textwrap

import pytest
import torch

from combou_core.checkpoint import DivergenceError
from combou_core.config import EnsembleConfig
from combou_core.dynamics import ProbabilisticEnsemble, _split_counts, train_ensemble
from combou_core import nets
from combou_core.nets import EnsembleLinear, EnsembleMLP

NOISE_STD = torch.tensor([0.1, 0.3])
FAST = dict(ensemble_size=5, elites=3, hidden=(64, 64), weight_decay=(1e-5, 1e-5, 1e-5))


def linear_gaussian(n: int, A: torch.Tensor, std: torch.Tensor, gen: torch.Generator):
    x = torch.randn(n, A.shape[0], generator=gen)
    return x, x @ A + torch.randn(n, A.shape[1], generator=gen) * std


# --- batched members ---------------------------------------------------------------------------------
def test_ensemble_linear_equals_per_member_matmul(monkeypatch):
    torch.manual_seed(0)
    layer = EnsembleLinear(4, 3, 5)
    x = torch.randn(4, 7, 3)
    out = layer(x)
    assert out.shape == (4, 7, 5)
    for e in range(4):
        torch.testing.assert_close(out[e], x[e] @ layer.weight[e] + layer.bias[e], rtol=1e-6, atol=1e-6)
    shared = torch.randn(7, 3)  # a 2-D input goes to every member
    out = layer(shared)
    for e in range(4):
        torch.testing.assert_close(out[e], shared @ layer.weight[e] + layer.bias[e], rtol=1e-6, atol=1e-6)
    # One batched op, no Python loop over members.
    tree = ast.parse(textwrap.dedent(inspect.getsource(EnsembleLinear.forward)))
    assert not any(isinstance(n, (ast.For, ast.While, ast.comprehension)) for n in ast.walk(tree))
    calls = []
    real = torch.baddbmm
    monkeypatch.setattr(torch, "baddbmm", lambda *a, **k: calls.append(1) or real(*a, **k))
    layer(x)
    assert calls == [1]


def test_ensemble_linear_single_output_matches_the_batched_matmul():
    """Whatever kernel serves a one-unit head (the critics' Q output), values and gradients are those
    of x @ W[e] + b[e]; checked against torch.baddbmm and by finite differences."""
    torch.manual_seed(0)
    layer = EnsembleLinear(3, 6, 1).double()
    x = torch.randn(3, 9, 6, dtype=torch.float64, requires_grad=True)
    out = layer(x)
    ref_x = x.detach().clone().requires_grad_(True)
    w = layer.weight.detach().clone().requires_grad_(True)
    b = layer.bias.detach().clone().requires_grad_(True)
    ref = torch.baddbmm(b, ref_x, w)
    assert out.shape == ref.shape == (3, 9, 1)
    torch.testing.assert_close(out, ref)
    g = torch.randn_like(ref)
    out.backward(g)
    ref.backward(g)
    torch.testing.assert_close(x.grad, ref_x.grad)
    torch.testing.assert_close(layer.weight.grad, w.grad)
    torch.testing.assert_close(layer.bias.grad, b.grad)
    shared = torch.randn(5, 6, dtype=torch.float64, requires_grad=True)  # 2-D input, expanded to all members
    assert torch.autograd.gradcheck(lambda inp, W, B: _with_params(layer, W, B)(inp),
                                    (shared, layer.weight.detach().clone().requires_grad_(True),
                                     layer.bias.detach().clone().requires_grad_(True)))


def _with_params(layer: EnsembleLinear, W: torch.Tensor, B: torch.Tensor):
    def f(inp):
        clone = EnsembleLinear(layer.ensemble, layer.in_features, layer.out_features).double()
        del clone.weight, clone.bias
        clone.weight, clone.bias = W, B  # plain tensors so gradcheck can perturb them
        return clone(inp)
    return f


def test_ensemble_members_are_independent():
    torch.manual_seed(0)
    net = EnsembleMLP(3, 4, 2, (8, 8), "swish")
    x = torch.randn(5, 4)
    before = net(x).detach().clone()
    with torch.no_grad():
        for layer in net.layers:
            layer.weight[1].add_(1.0)
    after = net(x)
    torch.testing.assert_close(after[0], before[0])
    torch.testing.assert_close(after[2], before[2])
    assert not torch.allclose(after[1], before[1])
    # Members are initialised independently.
    assert not torch.allclose(net.layers[0].weight[0], net.layers[0].weight[1])


# --- learning a known system -------------------------------------------------------------------------
def test_swish_members_match_torch_silu_in_values_and_gradients():
    """The CPU training path's SiLU (derivative formed in the forward, in the pre-activation's buffer)
    against F.silu through autograd: outputs, weight and input gradients."""
    torch.manual_seed(0)
    net = EnsembleMLP(3, 4, 2, (16, 16), "swish").double()
    x = torch.randn(3, 50, 4, dtype=torch.float64, requires_grad=True)

    def run(silu):
        net.act = silu
        net.zero_grad()
        x.grad = None
        out = net(x)
        (out * torch.linspace(-1, 1, out.numel(), dtype=out.dtype).view_as(out)).sum().backward()
        return out.detach(), [p.grad.clone() for p in net.parameters()] + [x.grad.clone()]

    mine, g_mine = run(nets._silu_)
    ref, g_ref = run(torch.nn.functional.silu)
    torch.testing.assert_close(mine, ref)
    for a, b in zip(g_mine, g_ref):
        torch.testing.assert_close(a, b)
    with torch.no_grad():  # inference takes torch's silu, and leaves its input alone
        h = torch.randn(5, 7)
        torch.testing.assert_close(nets._silu_(h), torch.nn.functional.silu(h))


def test_the_optimizer_applies_the_per_layer_decay():
    """One step of `optimizer()` on `loss` equals one plain-Adam step on `loss + decay_loss` (the L2
    gradient wd·W added inside Adam), and a decay of 0 changes the step."""
    torch.manual_seed(0)
    cfg = EnsembleConfig(ensemble_size=3, elites=2, hidden=(8, 8), weight_decay=(0.3, 0.1, 0.5), lr=1e-2)
    a = ProbabilisticEnsemble(4, 2, cfg)
    b = ProbabilisticEnsemble(4, 2, cfg)
    b.load_state_dict(a.state_dict())
    x, y = torch.randn(3, 20, 4), torch.randn(3, 20, 2)
    opt_a = a.optimizer()
    opt_b = torch.optim.Adam(b.parameters(), lr=1e-2)
    for _ in range(3):
        opt_a.zero_grad()
        a.loss(x, y).backward()
        opt_a.step()
        opt_b.zero_grad()
        (b.loss(x, y) + b.decay_loss()).backward()
        opt_b.step()
    for (k, pa), pb in zip(a.named_parameters(), b.parameters()):
        torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-6, msg=k)
    assert float(a.decay_loss().detach()) > 0
    c = ProbabilisticEnsemble(4, 2, cfg.replace(weight_decay=(0.0, 0.0, 0.0)))
    c.load_state_dict(b.state_dict())
    opt_c = c.optimizer()
    opt_c.zero_grad()
    c.loss(x, y).backward()
    opt_c.step()
    opt_a.zero_grad()
    a.loss(x, y).backward()
    opt_a.step()
    assert not torch.allclose(a.net.layers[0].weight, c.net.layers[0].weight)


def test_learns_linear_gaussian_system_to_the_noise_floor():
    gen = torch.Generator().manual_seed(0)
    A = torch.randn(3, 2, generator=gen) * 0.5
    x, y = linear_gaussian(4000, A, NOISE_STD, gen)
    cfg = EnsembleConfig(**FAST, max_epochs=60)
    model = ProbabilisticEnsemble(3, 2, cfg)
    history = list(train_ensemble(model, x, y, seed=0))

    # Early stopping ended training before the cap.
    assert len(history) < cfg.max_epochs, f"ran all {len(history)} epochs"
    assert [h["epoch"] for h in history] == list(range(1, len(history) + 1))

    floor = float(NOISE_STD.pow(2).mean())  # per-member MSE averages over the output dims
    elite_mse = model.holdout_mse[model.elites]
    assert float(elite_mse.max()) < 1.15 * floor, (elite_mse, floor)

    # holdout_mse is the holdout error of the restored (best-snapshot) members: recompute it on the
    # same split train_ensemble drew (torch.randperm with a generator seeded by `seed`).
    perm = torch.randperm(4000, generator=torch.Generator().manual_seed(0))
    hold = perm[:min(int(cfg.holdout_fraction * 4000), cfg.max_holdout)]
    torch.testing.assert_close(model.member_mse(x[hold], y[hold]), model.holdout_mse)

    # Elites are exactly the members with the lowest holdout error.
    assert set(model.elites.tolist()) == set(torch.argsort(model.holdout_mse)[:cfg.elites].tolist())
    assert len(set(model.elites.tolist())) == cfg.elites

    # On fresh inputs: the mean is the true map, the predicted std the true noise, per dim.
    x_test = torch.randn(2000, 3, generator=gen)
    mean_err = (model.predict_mean(x_test) - x_test @ A).pow(2).mean()
    assert float(mean_err) < 0.1 * floor
    with torch.no_grad():
        _, logvar = model(x_test)
    std = (0.5 * logvar[model.elites]).exp().mean(dim=(0, 1))
    assert torch.all((std - NOISE_STD).abs() < 0.2 * NOISE_STD), (std, NOISE_STD)


def test_labeled_fraction_upsamples_the_small_labeled_source():
    """L (200 rows) and U (5000 rows) follow different linear maps; with labeled_fraction = 0.9 the
    model follows L's map much more closely than when both are sampled in proportion (None)."""
    gen = torch.Generator().manual_seed(1)
    A_L = torch.randn(3, 2, generator=gen)
    A_U = -A_L
    std = torch.tensor([0.05, 0.05])
    xL, yL = linear_gaussian(200, A_L, std, gen)
    xU, yU = linear_gaussian(5000, A_U, std, gen)
    x, y = torch.cat([xL, xU]), torch.cat([yL, yU])
    source = torch.cat([torch.ones(200, dtype=torch.bool), torch.zeros(5000, dtype=torch.bool)])
    x_test = torch.randn(2000, 3, generator=gen)

    errors = {}
    for frac in (0.9, None):
        cfg = EnsembleConfig(**FAST, max_epochs=15, labeled_fraction=frac, epoch_size=2560)
        model = ProbabilisticEnsemble(3, 2, cfg)
        for _ in train_ensemble(model, x, y, source=source, seed=0):
            pass
        errors[frac] = float((model.predict_mean(x_test) - x_test @ A_L).pow(2).mean())
    # Proportional sampling sees ~4% L: it mostly learns U's map (error ~ |2 A_L|^2 per dim).
    assert errors[0.9] < 0.25 * errors[None], errors


def test_labeled_fraction_sets_the_share_of_each_minibatch(monkeypatch):
    gen = torch.Generator().manual_seed(2)
    xL, xU = torch.randn(100, 2, generator=gen) + 100.0, torch.randn(1000, 2, generator=gen)  # L is marked by x > 50
    x = torch.cat([xL, xU])
    y = x[:, :1].clone()
    source = torch.arange(1100) < 100
    cfg = EnsembleConfig(ensemble_size=2, elites=1, hidden=(8,), weight_decay=(0.0, 0.0), max_epochs=1,
                         labeled_fraction=0.75, batch_size=64, epoch_size=128)
    model = ProbabilisticEnsemble(2, 1, cfg)
    shares = []
    real_loss = ProbabilisticEnsemble.loss

    def spy(self, xb, yb):
        shares.append(float((xb[..., 0] > 50).float().mean()))
        assert xb.shape == (2, 64, 2)  # (members, batch, in): one bootstrap draw per member
        return real_loss(self, xb, yb)

    monkeypatch.setattr(ProbabilisticEnsemble, "loss", spy)
    list(train_ensemble(model, x, y, source=source))
    assert shares == [48 / 64] * 2
    assert _split_counts(256, [0.9, 0.1]) == [230, 26]
    assert sum(_split_counts(255, [1 / 3, 2 / 3])) == 255


def test_sample_draws_from_the_elites_only():
    torch.manual_seed(0)
    cfg = EnsembleConfig(ensemble_size=4, elites=2, hidden=(16,), weight_decay=(0.0, 0.0))
    model = ProbabilisticEnsemble(3, 2, cfg)
    with torch.no_grad():
        model.net.layers[-1].bias[:, :, :2] += torch.tensor([0.0, 10.0, 20.0, 30.0]).view(4, 1, 1)  # member means far apart
        model.elites.copy_(torch.tensor([1, 3]))
    x = torch.randn(4000, 3)
    s = model.sample(x)
    mean, _ = model(x)
    nearest = (s.unsqueeze(0) - mean).pow(2).sum(-1).argmin(0)  # (B,) member closest to each draw
    counts = torch.bincount(nearest, minlength=4)
    assert counts[0] == 0 and counts[2] == 0
    assert 1700 < counts[1] < 2300 and 1700 < counts[3] < 2300, counts  # uniform over the elites
    torch.testing.assert_close(model.predict_mean(x, chunk=1000), mean[[1, 3]].mean(0))


def test_train_ensemble_is_deterministic():
    gen = torch.Generator().manual_seed(3)
    x, y = linear_gaussian(600, torch.randn(3, 2, generator=gen), NOISE_STD, gen)
    cfg = EnsembleConfig(ensemble_size=3, elites=2, hidden=(16, 16), weight_decay=(0.0, 0.0, 0.0), max_epochs=4)
    runs = []
    for _ in range(2):
        torch.manual_seed(0)  # initial weights come from the caller's generator
        model = ProbabilisticEnsemble(3, 2, cfg)
        runs.append((list(train_ensemble(model, x, y, seed=5)), model.state_dict()))
    assert runs[0][0] == runs[1][0]
    for k, v in runs[0][1].items():
        assert torch.equal(v, runs[1][1][k]), k


def test_train_ensemble_divergence_names_the_model():
    gen = torch.Generator().manual_seed(4)
    x, y = linear_gaussian(300, torch.randn(3, 2, generator=gen), NOISE_STD, gen)
    cfg = EnsembleConfig(ensemble_size=2, elites=1, hidden=(16,), weight_decay=(0.0, 0.0), lr=1e12, max_epochs=50)
    with pytest.raises(DivergenceError, match=r"reward diverged at epoch \d+: reward/"):
        for _ in train_ensemble(ProbabilisticEnsemble(3, 2, cfg), x, y * 1e20, name="reward"):
            pass
