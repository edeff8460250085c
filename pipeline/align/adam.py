"""Adam (Kingma and Ba), the update torch.optim.Adam makes with its defaults (betas
0.9 and 0.999, eps 1e-8, no weight decay, no amsgrad) on CPU tensors, written out.

torch.optim's first step imports torch's dynamo compiler (1.4 s of CPU and 70 MB per
process, measured on the 8-object room of docs/benchmarks.md) for a few element-wise
operations on tensors of a handful of values; this is those operations, in the same
order, so a fit takes the same steps to the last bit (tests/test_align.py).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

BETA1 = 0.9
BETA2 = 0.999
EPS = 1e-8


class Adam:
    """Adam over groups of (parameters, learning rate). `step(factor)` moves each
    parameter that has a gradient by the group's rate x `factor` (a schedule's value for
    this step, as torch's LambdaLR would set it); `zero_grad()` drops the gradients."""

    def __init__(self, groups: Sequence[tuple[Sequence[torch.Tensor], float]]):
        self.groups = [(list(params), float(lr)) for params, lr in groups]
        self._state: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        self._steps: dict[int, int] = {}

    def zero_grad(self) -> None:
        for params, _ in self.groups:
            for p in params:
                p.grad = None

    @torch.no_grad()
    def step(self, factor: float = 1.0) -> None:
        for params, base_lr in self.groups:
            lr = base_lr * factor
            for p in params:
                if p.grad is None:
                    continue
                key = id(p)
                if key not in self._state:
                    self._state[key] = (torch.zeros_like(p), torch.zeros_like(p))
                    self._steps[key] = 0
                exp_avg, exp_avg_sq = self._state[key]
                self._steps[key] += 1
                step = self._steps[key]
                exp_avg.lerp_(p.grad, 1 - BETA1)
                exp_avg_sq.mul_(BETA2).addcmul_(p.grad, p.grad, value=1 - BETA2)
                step_size = lr / (1 - BETA1**step)
                denom = (exp_avg_sq.sqrt() / (1 - BETA2**step) ** 0.5).add_(EPS)
                p.addcdiv_(exp_avg, denom, value=-step_size)
