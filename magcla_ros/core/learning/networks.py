"""Per-agent MLPs that run every agent in one batched matmul per layer.

:class:`StackedMLP` holds layer ``k`` of all agents as one weight tensor ``(n_agents, in, out)``
and one bias ``(n_agents, 1, out)``; an input ``(n_agents, batch, in)`` passes every layer with a
single ``torch.baddbmm``. Agent *i*'s parameters are the slices ``[i]``: no agent's output or
gradient depends on another agent's slice, and because Adam is element-wise, one Adam over the
stacked tensors is exactly one Adam per agent.

:class:`PerAgentMLP` is the plain reference (a Python loop over separate ``nn.Linear``
modules) with the same interface; tests prove both compute the same numbers, and the update
benchmark compares their speed.

For one update the learner *binds* each network (:meth:`StackedMLP.bind`): the stacked hidden
weights are cast to the compute dtype (bf16) once per update instead of once per op, the output
layer stays fp32, and :meth:`BoundStackedMLP.detached` reuses the same casts as constants (the
actor loss sees the critic through them: gradients reach the actions, never the critic).
"""
from __future__ import annotations

import math
from typing import Literal

import torch
from torch import nn

OutputActivation = Literal['tanh', 'none']


def _init_linear_(weight: torch.Tensor, bias: torch.Tensor, fan_in: int,
                  generator: torch.Generator | None) -> None:
    """Initialize like ``nn.Linear``: weights and biases uniform in +-1/sqrt(fan_in)."""
    bound = 1.0 / math.sqrt(fan_in)
    with torch.no_grad():
        weight.uniform_(-bound, bound, generator=generator)
        bias.uniform_(-bound, bound, generator=generator)


class StackedMLP(nn.Module):
    """``n_agents`` independent MLPs, ReLU hidden layers, evaluated in one batched pass.

    Shapes: input ``(n_agents, batch, in_dim)`` -> output ``(n_agents, batch, out_dim)``.
    ``weights[k]`` is ``(n_agents, fan_in, fan_out)`` (x @ W convention), ``biases[k]`` is
    ``(n_agents, 1, fan_out)``.
    """

    def __init__(self, n_agents: int, in_dim: int, hidden_sizes: tuple[int, ...], out_dim: int,
                 output_activation: OutputActivation = 'none',
                 generator: torch.Generator | None = None):
        super().__init__()
        self.n_agents = n_agents
        self.sizes = (in_dim, *hidden_sizes, out_dim)
        self.output_activation = output_activation
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(self.sizes[:-1], self.sizes[1:]):
            weight = torch.empty(n_agents, fan_in, fan_out)
            bias = torch.empty(n_agents, 1, fan_out)
            _init_linear_(weight, bias, fan_in, generator)
            self.weights.append(nn.Parameter(weight))
            self.biases.append(nn.Parameter(bias))

    @property
    def n_layers(self) -> int:
        """Number of linear layers (hidden layers + output layer)."""
        return len(self.weights)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Map ``(n_agents, batch, in_dim)`` to ``(n_agents, batch, out_dim)``.

        Under autocast the hidden layers run in bf16; the output layer always runs in fp32
        (it is tiny, and bf16's 3 significant digits would put +-0.4 of noise on Q-values near
        -100).
        """
        return stacked_forward(self.layer_tensors(), x, self.output_activation)

    def bind(self, hidden_dtype: torch.dtype | None = None) -> BoundStackedMLP:
        """Weights for one update: hidden layers cast to ``hidden_dtype`` (None: as they are).

        The casts are recorded by autograd, so gradients reach the fp32 master weights; the
        output layer stays fp32 (see :meth:`forward`). Under ``torch.no_grad`` nothing is
        recorded (target networks).
        """
        layers = self.layer_tensors()
        if hidden_dtype is not None:
            layers = [(weight.to(hidden_dtype), bias.to(hidden_dtype))
                      for weight, bias in layers[:-1]] + layers[-1:]
        return BoundStackedMLP(layers, self.output_activation)

    def layer_tensors(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per layer ``(weight (n_agents, in, out), bias (n_agents, 1, out))``, live tensors."""
        return list(zip(self.weights, self.biases))

    def per_agent_grad_norms(self) -> torch.Tensor:
        """``(n_agents,)`` L2 norm of each agent's own gradient slice (zeros without grads)."""
        squares = [p.grad.flatten(1).pow(2).sum(1) for p in self.parameters()
                   if p.grad is not None]
        if not squares:
            return torch.zeros(self.n_agents, device=self.weights[0].device)
        return torch.stack(squares).sum(0).sqrt()

    def scale_grads_(self, scale: torch.Tensor) -> None:
        """Multiply agent *i*'s gradient slice by ``scale[i]`` (per-agent clipping)."""
        for p in self.parameters():
            if p.grad is not None:
                p.grad.mul_(scale.view(-1, *([1] * (p.grad.dim() - 1))))


def stacked_forward(layers: list[tuple[torch.Tensor, torch.Tensor]], x: torch.Tensor,
                    output_activation: OutputActivation) -> torch.Tensor:
    """Run stacked ``(weight, bias)`` layers on ``x`` ``(n_agents, batch, in)``: ReLU, then out.

    The hidden layers compute in their weights' dtype (``x`` is cast once, on entry); the
    output layer in fp32.
    """
    *hidden, (out_weight, out_bias) = layers
    x = x.to(hidden[0][0].dtype if hidden else out_weight.dtype)
    for weight, bias in hidden:
        x = torch.baddbmm(bias, x, weight).relu_()   # in place: baddbmm keeps no output
    with torch.autocast(x.device.type, enabled=False):
        x = torch.baddbmm(out_bias, x.float(), out_weight)
    return torch.tanh(x) if output_activation == 'tanh' else x


class BoundStackedMLP:
    """A :class:`StackedMLP`'s weights as prepared for one update (see :meth:`StackedMLP.bind`)."""

    def __init__(self, layers: list[tuple[torch.Tensor, torch.Tensor]],
                 output_activation: OutputActivation):
        self.layers = layers
        self.output_activation = output_activation

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Map ``(n_agents, batch, in_dim)`` to ``(n_agents, batch, out_dim)``."""
        return stacked_forward(self.layers, x, self.output_activation)

    def detached(self) -> BoundStackedMLP:
        """Return the same weights as constants: gradients flow to the input only (no copy)."""
        return BoundStackedMLP([(weight.detach(), bias.detach()) for weight, bias in self.layers],
                               self.output_activation)


class PerAgentMLP(nn.Module):
    """Reference: separate ``nn.Linear`` modules per agent, run in a Python loop.

    Same interface, shapes and precision rules as :class:`StackedMLP`;
    :meth:`load_layer_tensors` gives it the same weights, and :meth:`layer_tensors` returns
    stacked copies of its weights.
    """

    def __init__(self, n_agents: int, in_dim: int, hidden_sizes: tuple[int, ...], out_dim: int,
                 output_activation: OutputActivation = 'none',
                 generator: torch.Generator | None = None):
        super().__init__()
        self.n_agents = n_agents
        self.sizes = (in_dim, *hidden_sizes, out_dim)
        self.output_activation = output_activation
        self.agents = nn.ModuleList()
        for _ in range(n_agents):
            linears = nn.ModuleList()
            for fan_in, fan_out in zip(self.sizes[:-1], self.sizes[1:]):
                linear = nn.Linear(fan_in, fan_out)
                _init_linear_(linear.weight, linear.bias, fan_in, generator)
                linears.append(linear)
            self.agents.append(linears)

    @property
    def n_layers(self) -> int:
        """Number of linear layers (hidden layers + output layer)."""
        return len(self.sizes) - 1

    def _forward_agent(self, linears: nn.ModuleList, x: torch.Tensor) -> torch.Tensor:
        for linear in linears[:-1]:
            x = torch.relu(linear(x))
        with torch.autocast(x.device.type, enabled=False):
            x = linears[-1](x.float())
        return torch.tanh(x) if self.output_activation == 'tanh' else x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Map ``(n_agents, batch, in_dim)`` to ``(n_agents, batch, out_dim)``, agent by agent."""
        return torch.stack([self._forward_agent(linears, x[i])
                            for i, linears in enumerate(self.agents)])

    def bind(self, hidden_dtype: torch.dtype | None = None) -> BoundPerAgentMLP:
        """Return the reference's counterpart of :meth:`StackedMLP.bind`: autocast per op."""
        return BoundPerAgentMLP(self, hidden_dtype, detach=False)

    def layer_tensors(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per layer stacked copies ``(weight (n_agents, in, out), bias (n_agents, 1, out))``."""
        return [(torch.stack([linears[k].weight.detach().t() for linears in self.agents]),
                 torch.stack([linears[k].bias.detach()[None] for linears in self.agents]))
                for k in range(self.n_layers)]

    def load_layer_tensors(self, tensors: list[tuple[torch.Tensor, torch.Tensor]]) -> None:
        """Set agent *i*'s weights from slice ``[i]`` of stacked ``(weight, bias)`` pairs."""
        with torch.no_grad():
            for i, linears in enumerate(self.agents):
                for linear, (weight, bias) in zip(linears, tensors):
                    linear.weight.copy_(weight[i].t())
                    linear.bias.copy_(bias[i, 0])

    def per_agent_grad_norms(self) -> torch.Tensor:
        """``(n_agents,)`` L2 norm of each agent's gradient."""
        norms = []
        for linears in self.agents:
            grads = [p.grad.pow(2).sum() for p in linears.parameters() if p.grad is not None]
            norms.append(torch.stack(grads).sum().sqrt() if grads
                         else torch.zeros((), device=self.agents[0][0].weight.device))
        return torch.stack(norms)

    def scale_grads_(self, scale: torch.Tensor) -> None:
        """Multiply agent *i*'s gradients by ``scale[i]``."""
        for i, linears in enumerate(self.agents):
            for p in linears.parameters():
                if p.grad is not None:
                    p.grad.mul_(scale[i])


class BoundPerAgentMLP:
    """A :class:`PerAgentMLP` run under autocast to ``hidden_dtype`` (None: fp32).

    ``detach``: the weights are used as constants (gradients flow to the input only).
    """

    def __init__(self, net: PerAgentMLP, hidden_dtype: torch.dtype | None, detach: bool):
        self.net = net
        self.hidden_dtype = hidden_dtype
        self.detach = detach

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Map ``(n_agents, batch, in_dim)`` to ``(n_agents, batch, out_dim)``, agent by agent."""
        with torch.autocast(x.device.type, dtype=self.hidden_dtype or torch.bfloat16,
                            enabled=self.hidden_dtype is not None):
            if not self.detach:
                return self.net(x)
            params = {name: p.detach() for name, p in self.net.named_parameters()}
            return torch.func.functional_call(self.net, params, (x,))

    def detached(self) -> BoundPerAgentMLP:
        """Return the same network with its weights as constants."""
        return BoundPerAgentMLP(self.net, self.hidden_dtype, detach=True)


AgentMLP = StackedMLP | PerAgentMLP
BoundMLP = BoundStackedMLP | BoundPerAgentMLP


def make_mlp(kind: Literal['stacked', 'loop'], n_agents: int, in_dim: int,
             hidden_sizes: tuple[int, ...], out_dim: int,
             output_activation: OutputActivation = 'none',
             generator: torch.Generator | None = None) -> AgentMLP:
    """Build a :class:`StackedMLP` ('stacked') or the reference :class:`PerAgentMLP` ('loop')."""
    cls = {'stacked': StackedMLP, 'loop': PerAgentMLP}[kind]
    return cls(n_agents, in_dim, hidden_sizes, out_dim, output_activation, generator)


def load_layer_tensors_(net: AgentMLP, tensors: list[tuple[torch.Tensor, torch.Tensor]]) -> None:
    """Copy stacked ``(weight, bias)`` pairs into either kind of network."""
    if isinstance(net, PerAgentMLP):
        net.load_layer_tensors(tensors)
        return
    with torch.no_grad():
        for (weight, bias), (new_weight, new_bias) in zip(net.layer_tensors(), tensors):
            weight.copy_(new_weight)
            bias.copy_(new_bias)


def actor_from_tensors(tensors: dict[str, torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """Run one exported actor: ``layer{k}.weight`` (out, in) / ``layer{k}.bias`` (out,).

    ReLU after every layer but the last, tanh after the last: exactly an agent's slice of a
    :class:`StackedMLP` actor (see ``MultiAgentDDPG.agent_actor_tensors``).
    """
    n_layers = len([key for key in tensors if key.endswith('.weight')])
    for k in range(n_layers):
        x = torch.nn.functional.linear(x, tensors[f'layer{k}.weight'], tensors[f'layer{k}.bias'])
        x = torch.relu(x) if k < n_layers - 1 else torch.tanh(x)
    return x
