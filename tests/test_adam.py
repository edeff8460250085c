"""pipeline.align.adam against torch.optim.Adam with its defaults and a LambdaLR
schedule, as the aligners used it: the same parameters to the last bit."""

import math

import torch

from pipeline.align.adam import Adam


def _problem(seed: int):
    g = torch.Generator().manual_seed(seed)
    params = [torch.randn(shape, generator=g, dtype=torch.float32).requires_grad_() for shape in [(5,), (5, 3), (5, 3)]]
    target = torch.randn(5, 3, generator=g)

    def loss(rot, t, s):
        # Non-convex and coupled, with gradients of very different sizes per group.
        return ((torch.cos(rot)[:, None] * t + torch.exp(s) - target) ** 2).sum() + 1e-3 * (t**4).sum()

    return params, loss


def _schedule(k: int) -> float:
    return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(k / 29, 1.0)))


def test_steps_equal_torch_adam_with_a_lambda_schedule():
    lrs = [0.05, 0.02, 0.3]
    ours, loss = _problem(1)
    theirs, _ = _problem(1)
    opt = Adam([([p], lr) for p, lr in zip(ours, lrs, strict=True)])
    ref = torch.optim.Adam([{"params": [p], "lr": lr} for p, lr in zip(theirs, lrs, strict=True)])
    decay = torch.optim.lr_scheduler.LambdaLR(ref, _schedule)
    for k in range(30):
        # The third group is frozen for a few steps (no gradient): both skip it then.
        frozen = 10 <= k < 14
        for params in (ours, theirs):
            params[2].requires_grad_(not frozen)
        opt.zero_grad()
        loss(*ours).backward()
        opt.step(_schedule(k))
        ref.zero_grad()
        loss(*theirs).backward()
        ref.step()
        decay.step()
        for a, b in zip(ours, theirs, strict=True):
            assert torch.equal(a, b), f"step {k}: {(a - b).abs().max()}"
    assert not torch.equal(ours[0], _problem(1)[0][0])  # it moved
