"""Batched seeds: K independent copies of one network trained as one batched
model, and the Adam that steps them.

``Stack(modules)`` takes K modules of one architecture (each initialised from
its own seed) and builds ``Stack.module``: a copy of the first in which every
``nn.Linear`` is a ``StackedLinear`` holding the K copies' weights
``[K, out, in]`` and biases ``[K, 1, out]``, so an input ``[K, B, in]`` goes
through all K in one ``baddbmm`` per layer (the way CORL's
``VectorizedLinear`` holds an ensemble of critics). An ensemble layer
(``policy._BatchedLinear``, already ``[M, in, out]``) is concatenated
instead: K ensembles of M members become one of K x M (convolutions the
same way: ``vision.StackedConv2d``, ``vision.BatchedConv2d``). The rest of a
network's forward (ReLU, clamps, concatenations on the last dimension, sums
over it) does not depend on the rank of its inputs, so it runs unchanged.

Member k computes exactly what the plain network of seed k computes: per
member, ``baddbmm`` makes the same BLAS call as ``nn.Linear``'s ``addmm``, and
elementwise kernels give every element the same result whatever the tensor's
size. Seed k of a batched run therefore matches the single run of seed k bit
for bit on the CPU (``tests/unit/test_learn.py`` checks it), and a single run
is the batched code with K = 1.

``Stack.member(k)`` is a plain module of the template's class holding member
k's weights (what a checkpoint stores); ``Stack.member_state(k)`` /
``load_member(k, state)`` move weights in and out by the template's
state_dict keys.

``Adam`` is torch's Adam (``torch.optim.Adam``'s single-tensor arithmetic, op
for op: L2 weight decay added to the gradient, ``lerp_`` for the first
moment, the bias corrections in Python floats) over stacked parameters, with
one step count per member and ``step(members)`` to step only some of them
(COIL's seeds end their curricula at different times). Its state moves per
member too (``member_state`` / ``load_member_state``), so each seed's
resumable checkpoint is that of a single run.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from oil_nodes.learn.policy import _BatchedLinear
from oil_nodes.learn.vision import BatchedConv2d, StackedConv2d


class StackedLinear(nn.Module):
    """K independent ``nn.Linear`` layers: [K, B, in] -> [K, B, out] in one ``baddbmm``."""

    def __init__(self, layers: Sequence[nn.Linear]):
        super().__init__()
        self.weight = nn.Parameter(torch.stack([layer.weight.detach() for layer in layers]).clone())
        self.bias = nn.Parameter(torch.stack([layer.bias.detach() for layer in layers]).unsqueeze(1).clone())

    def forward(self, x: Tensor) -> Tensor:
        if self.weight.shape[1] == 1 and self.weight.shape[0] > 1:
            # One output: a batched matmul takes another kernel than nn.Linear's (a matrix-vector
            # product), and results differ in the last bits; per member, it is nn.Linear's call.
            return torch.stack([torch.addmm(self.bias[k], x[k], self.weight[k].t()) for k in range(self.weight.shape[0])])
        return torch.baddbmm(self.bias, x, self.weight.transpose(1, 2))  # nn.Linear's addmm(b, x, W^T), per member


def _concatenated(layers: Sequence[_BatchedLinear]) -> _BatchedLinear:
    out = copy.deepcopy(layers[0])
    with torch.no_grad():
        out.weight = nn.Parameter(torch.cat([layer.weight.detach() for layer in layers]).clone())
        out.bias = nn.Parameter(torch.cat([layer.bias.detach() for layer in layers]).clone())
    return out


def _batched(modules: Sequence[nn.Module]) -> nn.Module:
    """A copy of ``modules[0]`` whose linear layers hold every member's weights."""
    top = copy.deepcopy(modules[0])
    by_name = [dict(m.named_modules()) for m in modules]
    for name, sub in list(top.named_modules()):
        if isinstance(sub, (nn.Linear, _BatchedLinear, nn.Conv2d, BatchedConv2d)):
            layers = [named[name] for named in by_name]
            if isinstance(sub, nn.Linear):
                new = StackedLinear(layers)
            elif isinstance(sub, nn.Conv2d):
                new = StackedConv2d(layers)
            else:  # an ensemble's layer: K ensembles of M are one of K x M
                new = _concatenated(layers)
            parent_name, _, child = name.rpartition(".")
            parent = top.get_submodule(parent_name) if parent_name else top
            parent._modules[child] = new
    if hasattr(top, "members"):  # an ensemble of M per seed is one of K x M
        top.members = int(top.members) * len(modules)
    return top


class Stack:
    """K members of one architecture as one batched module (``module``)."""

    def __init__(self, members: Sequence[nn.Module]):
        if not members:
            raise ValueError("Stack: no members")
        self.size = len(members)
        self.template = copy.deepcopy(members[0])  # the plain architecture (a member's class and config)
        self.module = _batched(members)
        self._shapes = {k: v.shape for k, v in self.template.state_dict().items()}
        if list(self._shapes) != list(self.module.state_dict()):
            raise ValueError("Stack: the batched module's tensors do not line up with the member's")

    def to(self, device: torch.device) -> Stack:
        self.module.to(device)
        return self

    def parameters(self) -> list[nn.Parameter]:
        return list(self.module.parameters())

    def member_parameter_shapes(self) -> list[torch.Size]:
        return [p.shape for p in self.template.parameters()]

    def _slice(self, t: Tensor, k: int, shape: torch.Size) -> Tensor:
        g = t.shape[0] // self.size
        return t[k * g:(k + 1) * g].reshape(shape)

    def member_state(self, k: int) -> dict[str, Tensor]:
        """Member k's state_dict (the template's keys and shapes), detached copies."""
        sd = self.module.state_dict()
        return {name: self._slice(sd[name].detach(), k, shape).clone() for name, shape in self._shapes.items()}

    @torch.no_grad()
    def load_member(self, k: int, state: dict[str, Tensor]) -> None:
        missing = sorted(set(self._shapes) ^ set(state))
        if missing:
            raise KeyError(f"member state: unexpected or missing tensors {missing}")
        sd = self.module.state_dict()
        for name, shape in self._shapes.items():
            if tuple(state[name].shape) != tuple(shape):
                raise RuntimeError(f"member state: {name} has shape {tuple(state[name].shape)}, expected {tuple(shape)}")
            target = sd[name]
            g = target.shape[0] // self.size
            target[k * g:(k + 1) * g].copy_(state[name].reshape(target[k * g:(k + 1) * g].shape))

    def member(self, k: int) -> nn.Module:
        """A plain module (the template's class) with member k's weights, on the module's device."""
        m = copy.deepcopy(self.template)
        m.load_state_dict(self.member_state(k))
        device = next(self.module.parameters()).device
        return m.to(device)


class Adam:
    """torch.optim.Adam's arithmetic over stacked parameters (leading dimension
    K x group), one step count per member; ``step(members)`` steps only those."""

    def __init__(self, params: Sequence[nn.Parameter], members: int, lr: float, betas: Sequence[float] = (0.9, 0.999),
                 weight_decay: float = 0.0, eps: float = 1e-8):
        self.params = list(params)
        self.members = int(members)
        self.lr, self.betas, self.weight_decay, self.eps = float(lr), (float(betas[0]), float(betas[1])), \
            float(weight_decay), float(eps)
        self.exp_avgs = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.exp_avg_sqs = [torch.zeros_like(p, memory_format=torch.preserve_format) for p in self.params]
        self.steps = [0] * self.members

    def zero_grad(self) -> None:
        for p in self.params:
            p.grad = None

    @torch.no_grad()
    def step(self, members: Sequence[int] | None = None) -> None:
        everyone = members is None or len(members) == self.members
        chosen = list(range(self.members)) if members is None else sorted(int(k) for k in members)
        if not chosen:
            return
        counts = {self.steps[k] + 1 for k in chosen}
        if everyone and len(counts) == 1:  # the usual case: every member, one step count
            self._update(self.params, [p.grad for p in self.params], self.exp_avgs, self.exp_avg_sqs, counts.pop())
        else:
            for count in sorted(counts):  # members grouped by step count, updated through index_select/copy
                group = [k for k in chosen if self.steps[k] + 1 == count]
                self._update_rows(group, count)
        for k in chosen:
            self.steps[k] += 1

    def _rows(self, t: Tensor, members: list[int]) -> Tensor:
        g = t.shape[0] // self.members
        return torch.tensor([k * g + j for k in members for j in range(g)], device=t.device, dtype=torch.long)

    def _update_rows(self, members: list[int], count: int) -> None:
        rows = [self._rows(p, members) for p in self.params]
        params = [p.index_select(0, r) for p, r in zip(self.params, rows)]
        grads = [p.grad.index_select(0, r) for p, r in zip(self.params, rows)]
        m = [t.index_select(0, r) for t, r in zip(self.exp_avgs, rows)]
        v = [t.index_select(0, r) for t, r in zip(self.exp_avg_sqs, rows)]
        self._update(params, grads, m, v, count)
        for full, part, r in zip(self.params + self.exp_avgs + self.exp_avg_sqs, params + m + v, rows * 3):
            full.index_copy_(0, r, part)

    def _update(self, params: list[Tensor], grads: list[Tensor], exp_avgs: list[Tensor], exp_avg_sqs: list[Tensor],
                step: int) -> None:
        beta1, beta2 = self.betas
        if self.weight_decay != 0:
            grads = torch._foreach_add(grads, params, alpha=self.weight_decay)
        torch._foreach_lerp_(exp_avgs, grads, 1 - beta1)
        torch._foreach_mul_(exp_avg_sqs, beta2)
        torch._foreach_addcmul_(exp_avg_sqs, grads, grads, value=1 - beta2)
        bias_correction1 = 1 - beta1 ** step
        bias_correction2 = 1 - beta2 ** step
        step_size = self.lr / bias_correction1
        denom = torch._foreach_sqrt(exp_avg_sqs)
        torch._foreach_div_(denom, bias_correction2 ** 0.5)
        torch._foreach_add_(denom, self.eps)
        torch._foreach_addcdiv_(params, exp_avgs, denom, value=-step_size)

    def reset(self) -> None:
        """Fresh moments and step counts (BCND's re-initialised members)."""
        for t in self.exp_avgs + self.exp_avg_sqs:
            t.zero_()
        self.steps = [0] * self.members

    # -- state, per member -----------------------------------------------------
    def member_state(self, k: int, shapes: Sequence[torch.Size], prefix: str) -> tuple[dict[str, Tensor], dict[str, Any]]:
        """Member k's moments (shaped as the member's parameters) and its step count."""
        tensors = {}
        for i, (m, v, shape) in enumerate(zip(self.exp_avgs, self.exp_avg_sqs, shapes)):
            g = m.shape[0] // self.members
            tensors[f"{prefix}.{i}.exp_avg"] = m[k * g:(k + 1) * g].reshape(shape).detach().to("cpu", copy=True)
            tensors[f"{prefix}.{i}.exp_avg_sq"] = v[k * g:(k + 1) * g].reshape(shape).detach().to("cpu", copy=True)
        meta = {"kind": "adam", "step": self.steps[k], "lr": self.lr, "betas": list(self.betas),
                "weight_decay": self.weight_decay, "eps": self.eps, "params": len(self.params)}
        return tensors, meta

    @torch.no_grad()
    def load_member_state(self, k: int, prefix: str, tensors: dict[str, Tensor], meta: dict[str, Any]) -> None:
        if meta.get("kind") != "adam" or int(meta.get("params", -1)) != len(self.params):
            raise ValueError(f"optimizer state {prefix}: not the state of this optimizer ({meta.get('kind')!r}, "
                             f"{meta.get('params')} parameters for {len(self.params)})")
        for i, (m, v) in enumerate(zip(self.exp_avgs, self.exp_avg_sqs)):
            g = m.shape[0] // self.members
            m[k * g:(k + 1) * g].copy_(tensors[f"{prefix}.{i}.exp_avg"].reshape(m[k * g:(k + 1) * g].shape))
            v[k * g:(k + 1) * g].copy_(tensors[f"{prefix}.{i}.exp_avg_sq"].reshape(v[k * g:(k + 1) * g].shape))
        self.steps[k] = int(meta["step"])
