"""Attention rollout on hand-made attention maps."""

import numpy as np
import pytest
import torch

from tclewm_rl.analysis import attention_rollout, rollout_matrix, upsample_map


def one_hot_attention(n, routes):
    """Each token attends to itself except the (query -> key) pairs in ``routes``; 1 head."""
    a = torch.eye(n)
    for q, k in routes.items():
        a[q] = 0.0
        a[q, k] = 1.0
    return a[None]  # [heads=1, N, N]


def test_uniform_block_with_residual_by_hand():
    # 3 tokens (CLS + 2 patches), uniform attention 1/3: (A + I)/2 has 2/3 on the diagonal, 1/6 off it.
    a = torch.full((2, 3, 3), 1 / 3)  # 2 identical heads
    identity = torch.eye(3).expand(2, 3, 3)  # a second block that attends to itself only
    r = attention_rollout([a, identity], grid=(1, 2))
    torch.testing.assert_close(r, torch.tensor([[1 / 6, 1 / 6]]))
    m = rollout_matrix([a])
    torch.testing.assert_close(torch.diagonal(m), torch.full((3,), 2 / 3))


def test_blocks_are_multiplied_in_order():
    # Block 1: patch 1 reads patch 2; block 2: CLS reads patch 1 -> CLS sees patch 2 through patch 1.
    n = 3
    first, second = one_hot_attention(n, {1: 2}), one_hot_attention(n, {0: 1})
    forward = attention_rollout([first, second], residual=False, grid=(1, 2))
    torch.testing.assert_close(forward, torch.tensor([[0.0, 1.0]]))
    # Reversed order: CLS reads patch 1 first; patch 1 changes only afterwards -> CLS sees patch 1.
    backward = attention_rollout([second, first], residual=False, grid=(1, 2))
    torch.testing.assert_close(backward, torch.tensor([[1.0, 0.0]]))


def test_heads_are_averaged_and_rows_stay_stochastic():
    n = 5  # CLS + 2x2 patches; head 0: CLS -> patch 1 (token 1), head 1: CLS -> patch 4 (token 4)
    a = torch.cat([one_hot_attention(n, {0: 1}), one_hot_attention(n, {0: 4})])  # [2, N, N]
    r = attention_rollout([a], residual=False)
    torch.testing.assert_close(r, torch.tensor([[0.5, 0.0], [0.0, 0.5]]))
    # Fusions differ: head 0 splits CLS over patches 1 and 2, head 1 puts it all on patch 1.
    b = torch.cat([one_hot_attention(n, {0: 1}), one_hot_attention(n, {0: 1})])
    b[0, 0, 1:3] = 0.5
    mean = attention_rollout([b], residual=False)
    torch.testing.assert_close(mean, torch.tensor([[0.75, 0.25], [0.0, 0.0]]))
    peak = attention_rollout([b], residual=False, head_fusion="max")  # max 1, 0.5; renormalised
    torch.testing.assert_close(peak, torch.tensor([[2 / 3, 1 / 3], [0.0, 0.0]]))
    g = torch.Generator().manual_seed(0)
    blocks = [torch.softmax(torch.randn(3, 3, n, n, generator=g), -1) for _ in range(4)]  # [B, H, N, N]
    m = rollout_matrix(blocks)
    torch.testing.assert_close(m.sum(-1), torch.ones(3, n))
    assert attention_rollout(blocks).shape == (3, 2, 2)


def test_errors():
    with pytest.raises(ValueError, match="not a square grid"):
        attention_rollout([torch.eye(4)[None]])
    with pytest.raises(ValueError, match="holds 4 patches"):
        attention_rollout([torch.eye(4)[None]], grid=(2, 2))
    with pytest.raises(ValueError, match="at least one block"):
        attention_rollout([])
    with pytest.raises(ValueError, match="head_fusion"):
        attention_rollout([torch.eye(5)[None]], head_fusion="sum")


def test_upsample_map():
    up = upsample_map(np.array([[0.0, 0.0], [0.0, 4.0]]), (8, 8))
    assert up.shape == (8, 8) and up.max() == pytest.approx(1.0) and up.min() == pytest.approx(0.0)
    assert up[-1, -1] == pytest.approx(1.0) and up[0, 0] == pytest.approx(0.0)
    assert np.all(upsample_map(np.ones((2, 2)), (4, 4)) == 0.0)
