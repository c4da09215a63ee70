"""Stacked per-agent MLPs compute what a loop over separate nn.Linear modules computes."""
import pytest
import torch

from magcla_ros.core.learning.networks import actor_from_tensors, PerAgentMLP, StackedMLP

N_AGENTS, IN_DIM, HIDDEN, OUT_DIM, BATCH = 4, 11, (16, 8), 3, 32


def twin_networks(activation: str) -> tuple[StackedMLP, PerAgentMLP]:
    stacked = StackedMLP(N_AGENTS, IN_DIM, HIDDEN, OUT_DIM, activation,
                         generator=torch.Generator().manual_seed(0))
    loop = PerAgentMLP(N_AGENTS, IN_DIM, HIDDEN, OUT_DIM, activation,
                       generator=torch.Generator().manual_seed(1))
    loop.load_layer_tensors(stacked.layer_tensors())
    return stacked, loop


@pytest.mark.parametrize('activation', ['tanh', 'none'])
def test_stacked_equals_per_agent_loop_forward_and_gradients(activation: str) -> None:
    stacked, loop = twin_networks(activation)
    x = torch.randn(N_AGENTS, BATCH, IN_DIM, generator=torch.Generator().manual_seed(2))
    x_stacked, x_loop = x.clone().requires_grad_(), x.clone().requires_grad_()
    out_stacked, out_loop = stacked(x_stacked), loop(x_loop)
    assert out_stacked.shape == (N_AGENTS, BATCH, OUT_DIM)
    torch.testing.assert_close(out_stacked, out_loop, rtol=1e-5, atol=1e-6)
    weights = torch.randn(N_AGENTS, BATCH, OUT_DIM, generator=torch.Generator().manual_seed(3))
    (out_stacked * weights).sum().backward()
    (out_loop * weights).sum().backward()
    torch.testing.assert_close(x_stacked.grad, x_loop.grad, rtol=1e-5, atol=1e-6)
    for k, (weight, bias) in enumerate(stacked.layer_tensors()):
        for i in range(N_AGENTS):
            linear = loop.agents[i][k]
            torch.testing.assert_close(weight.grad[i].t(), linear.weight.grad, rtol=1e-5,
                                       atol=1e-6)
            torch.testing.assert_close(bias.grad[i, 0], linear.bias.grad, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(stacked.per_agent_grad_norms(), loop.per_agent_grad_norms())


def test_agents_are_independent() -> None:
    stacked, _ = twin_networks('tanh')
    x = torch.randn(N_AGENTS, BATCH, IN_DIM)
    before = stacked(x)
    with torch.no_grad():
        stacked.weights[0][2].add_(1.0)   # change only agent 2's first layer
    after = stacked(x)
    changed = (before - after).abs().amax((1, 2))
    assert changed[2] > 0 and torch.all(changed[[0, 1, 3]] == 0)
    (after[1].sum()).backward()           # agent 1's output moves agent 1's slice only
    grad = stacked.weights[0].grad.abs().sum((1, 2))
    assert grad[1] > 0 and torch.all(grad[[0, 2, 3]] == 0)


def test_per_agent_gradient_scaling() -> None:
    stacked, _ = twin_networks('none')
    stacked(torch.randn(N_AGENTS, BATCH, IN_DIM)).sum().backward()
    norms = stacked.per_agent_grad_norms()
    stacked.scale_grads_((1.0 / norms))
    torch.testing.assert_close(stacked.per_agent_grad_norms(), torch.ones(N_AGENTS))


def test_actor_from_tensors_runs_one_agent_slice() -> None:
    stacked, _ = twin_networks('tanh')
    x = torch.randn(N_AGENTS, BATCH, IN_DIM)
    tensors = {}
    for k, (weight, bias) in enumerate(stacked.layer_tensors()):
        tensors[f'layer{k}.weight'] = weight[3].detach().t()
        tensors[f'layer{k}.bias'] = bias[3, 0].detach()
    torch.testing.assert_close(actor_from_tensors(tensors, x[3]), stacked(x)[3].detach())


def test_bf16_autocast_runs_and_stays_close() -> None:
    stacked, loop = twin_networks('none')
    x = torch.randn(N_AGENTS, BATCH, IN_DIM)
    reference = stacked(x)
    with torch.autocast('cpu', dtype=torch.bfloat16):
        out = stacked(x)
        out_loop = loop(x)
    # The output layer runs in fp32 by design; the hidden layers in bf16.
    assert out.dtype == torch.float32 and out_loop.dtype == torch.float32
    torch.testing.assert_close(out, reference, rtol=0.05, atol=0.05)
    assert not torch.equal(out, reference)   # bf16 really was used


@pytest.mark.parametrize('dtype', [None, torch.bfloat16])
def test_bound_weights_compute_what_autocast_computes(dtype: torch.dtype | None) -> None:
    stacked, loop = twin_networks('tanh')
    x = torch.randn(N_AGENTS, BATCH, IN_DIM)
    with torch.autocast('cpu', dtype=dtype or torch.bfloat16, enabled=dtype is not None):
        reference = stacked(x)
    bound = stacked.bind(dtype)
    assert all(w.dtype == (dtype or torch.float32) for w, _ in bound.layers[:-1])
    assert bound.layers[-1][0].dtype == torch.float32     # the output layer stays fp32
    torch.testing.assert_close(bound(x), reference, rtol=0, atol=0)
    torch.testing.assert_close(loop.bind(dtype)(x), reference, rtol=2e-2, atol=2e-2)


@pytest.mark.parametrize('kind', ['stacked', 'loop'])
def test_detached_weights_pass_gradients_to_the_input_only(kind: str) -> None:
    stacked, loop = twin_networks('none')
    net = stacked if kind == 'stacked' else loop
    x = torch.randn(N_AGENTS, BATCH, IN_DIM, requires_grad=True)
    live = net.bind()(x).sum()
    frozen = net.bind().detached()(x).sum()
    torch.testing.assert_close(frozen, live)
    (grad_x,) = torch.autograd.grad(frozen, x, retain_graph=True)
    torch.testing.assert_close(grad_x, torch.autograd.grad(live, x)[0])
    params = list(net.parameters())
    grads = torch.autograd.grad(frozen, [x, *params], allow_unused=True)
    assert all(g is None for g in grads[1:])
