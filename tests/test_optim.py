"""rlpipe.optim: hogwild's optimizer state in shared memory behaves as an optimizer's own;
rlpipe.schedules.learning_rate, the schedule every recipe's --lr-schedule names."""

import pytest
import torch

from rlpipe.optim import SharedOptimizerState, clip_grad_norm, make_optimizer
from rlpipe.schedules import learning_rate


def _grads(step: int, params: list[torch.nn.Parameter]) -> None:
    for i, param in enumerate(params):
        param.grad = torch.full_like(param, 0.1 * (step + 1) * (-1) ** i)


@pytest.mark.parametrize("kind", ["rmsprop", "adam"])
def test_shared_state_steps_as_the_optimizers_own(kind):
    torch.manual_seed(0)
    own_model, shared_model = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    shared_model.load_state_dict(own_model.state_dict())
    own = make_optimizer(own_model.parameters(), kind, lr=0.01)
    state = SharedOptimizerState(shared_model.parameters(), kind)
    shared = make_optimizer(shared_model.parameters(), kind, lr=0.01, shared=state)
    for step in range(3):
        for model, optimizer in ((own_model, own), (shared_model, shared)):
            _grads(step, list(model.parameters()))
            optimizer.step()
    for a, b in zip(own_model.parameters(), shared_model.parameters(), strict=True):
        assert torch.equal(a, b)
    assert [float(s["step"]) for s in state.tensors] == [3.0, 3.0]
    assert all(t.is_shared() for s in state.tensors for t in s.values())


@pytest.mark.parametrize("kind", ["rmsprop", "adam", "fused adam"])
def test_the_fast_steps_are_the_per_parameter_loops(kind):
    """make_optimizer takes torch's foreach implementations for speed, and with ``fused`` Adam's
    fused kernel; over 50 steps of a real loss they must give what the for-loop ones (the CPU
    default) give: foreach exactly, fused Adam to float32's rounding (its kernel orders the
    arithmetic its own way)."""
    fused = kind == "fused adam"
    kind = "adam" if fused else kind
    torch.manual_seed(0)
    fast = torch.nn.Sequential(torch.nn.Linear(5, 64), torch.nn.Tanh(), torch.nn.Linear(64, 3))
    slow = torch.nn.Sequential(torch.nn.Linear(5, 64), torch.nn.Tanh(), torch.nn.Linear(64, 3))
    slow.load_state_dict(fast.state_dict())
    start = [p.detach().clone() for p in fast.parameters()]
    ours = make_optimizer(fast.parameters(), kind, lr=0.01, eps=1e-5, fused=fused)
    options = {"alpha": 0.99} if kind == "rmsprop" else {}
    loop = {"rmsprop": torch.optim.RMSprop, "adam": torch.optim.Adam}[kind](
        slow.parameters(), lr=0.01, eps=1e-5, foreach=False, **options
    )
    for _ in range(50):
        x = torch.randn(32, 5)
        for model, optimizer in ((fast, ours), (slow, loop)):
            optimizer.zero_grad()
            model(x).pow(2).mean().backward()
            optimizer.step()
    for a, b, before in zip(fast.parameters(), slow.parameters(), start, strict=True):
        if fused:
            assert not torch.equal(a, b), "not the fused kernel"
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
        else:
            assert torch.equal(a, b)
        assert not torch.equal(a, before)


@pytest.mark.parametrize("max_norm", [1e-3, 100.0])
def test_clip_grad_norm_is_torchs_to_the_bit(max_norm):
    """The lean clip against ``nn.utils.clip_grad_norm_`` on a real loss's gradients, clipping
    (a small bound) and not; a parameter without a gradient takes torch's own function."""
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(5, 64), torch.nn.Tanh(), torch.nn.Linear(64, 3))
    params = list(net.parameters())
    net(torch.randn(32, 5)).pow(2).mean().backward()
    grads = [p.grad.clone() for p in params]
    reference = torch.nn.utils.clip_grad_norm_(params, max_norm)
    clipped = [p.grad.clone() for p in params]
    for param, grad in zip(params, grads, strict=True):
        param.grad = grad.clone()
    norm = clip_grad_norm(params, max_norm)
    assert torch.equal(norm, reference)
    assert all(torch.equal(p.grad, c) for p, c in zip(params, clipped, strict=True))
    changed = not all(torch.equal(p.grad, g) for p, g in zip(params, grads, strict=True))
    assert changed == (max_norm < float(reference)), "the bound did not decide the clipping"
    for param, grad in zip(params, grads, strict=True):
        param.grad = grad.clone()
    params[0].grad = None
    partial = clip_grad_norm(params, max_norm)
    for param, grad in zip(params[1:], grads[1:], strict=True):
        param.grad = grad.clone()
    assert torch.equal(partial, torch.nn.utils.clip_grad_norm_(params[1:], max_norm))


def test_fused_adam_on_shared_state_is_refused():
    model = torch.nn.Linear(3, 2)
    state = SharedOptimizerState(model.parameters(), "adam")
    with pytest.raises(ValueError, match="fused Adam keeps its own state"):
        make_optimizer(model.parameters(), "adam", lr=0.01, shared=state, fused=True)


def test_two_optimizers_on_one_shared_state_count_each_others_steps():
    """Hogwild: each worker's optimizer steps the same statistics and step count."""
    model = torch.nn.Linear(3, 2)
    state = SharedOptimizerState(model.parameters(), "adam")
    first = make_optimizer(model.parameters(), "adam", lr=0.01, shared=state)
    second = make_optimizer(model.parameters(), "adam", lr=0.01, shared=state)
    _grads(0, list(model.parameters()))
    first.step()
    second.step()
    assert [float(s["step"]) for s in state.tensors] == [2.0, 2.0]
    saved = state.state_dict()
    fresh = SharedOptimizerState(model.parameters(), "adam")
    fresh.load_state_dict(saved)
    for a, b in zip(fresh.tensors, state.tensors, strict=True):
        assert all(torch.equal(a[k], b[k]) for k in a)


def test_an_unknown_optimizer_is_named():
    with pytest.raises(ValueError, match="optimizer must be rmsprop or adam, got 'sgd'"):
        SharedOptimizerState(torch.nn.Linear(2, 1).parameters(), "sgd")
    with pytest.raises(ValueError, match="optimizer must be rmsprop or adam, got 'sgd'"):
        make_optimizer(torch.nn.Linear(2, 1).parameters(), "sgd", lr=0.1)


def test_learning_rate_schedules_by_hand_and_an_unknown_one_is_named():
    assert learning_rate("constant", 0.1, 0.9, 0.25) == 0.1
    assert learning_rate("linear", 0.1, 0.75, 0.25) == pytest.approx(0.025)
    assert learning_rate("cooldown", 0.1, 0.5, 0.25) == 0.1
    assert learning_rate("cooldown", 0.1, 0.875, 0.25) == pytest.approx(0.05)
    match = "schedule must be one of constant, linear, cooldown, got 'cosine'"
    with pytest.raises(ValueError, match=match):
        learning_rate("cosine", 0.1, 0.5, 0.25)
