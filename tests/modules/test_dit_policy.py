"""Visual-token pooling and the DiT flow-matching head."""

import pytest
import torch

from tclewm_rl.modules.dit_policy import DiTHead, DiTHeadConfig, VisualTokenPooler, visual_tokens


def _small_cfg(**kw):
    base = dict(token_dim=16, num_tasks=3, width=32, depth=2, heads=4)
    return DiTHeadConfig(**{**base, **kw})


def _randomise_zero_init(head: DiTHead) -> DiTHead:
    """AdaLN-zero makes a fresh head output exactly 0; give every parameter random values so that
    conditioning paths can be observed."""
    torch.manual_seed(1)
    with torch.no_grad():
        for p in head.parameters():
            p.normal_(0, 0.2)
    return head


# ----------------------------------------------------------------------------------------------
# visual tokens
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("batch", [(), (3,), (2, 5)])
@pytest.mark.parametrize("g", [4, 6, 8])
def test_visual_tokens_shape(batch, g):
    V, C = 2, 12
    out = visual_tokens(torch.randn(*batch, V, g * g, C), torch.randn(*batch, V, C))
    assert out.shape == (*batch, 34, C)


def test_visual_tokens_layout_cls_then_row_major_pooled_grid():
    V, g, C = 2, 8, 3
    patch = torch.randn(V, g * g, C)
    cls = torch.randn(V, C)
    out = visual_tokens(patch, cls)  # [34, C]
    grid = patch.reshape(V, g, g, C)
    for v in range(V):
        base = v * 17
        assert torch.equal(out[base], cls[v])
        for r in range(4):
            for c in range(4):
                ref = grid[v, 2 * r : 2 * r + 2, 2 * c : 2 * c + 2].mean(dim=(0, 1))
                torch.testing.assert_close(out[base + 1 + 4 * r + c], ref)


def test_visual_tokens_identity_at_grid_4():
    patch, cls = torch.randn(2, 16, 5), torch.randn(2, 5)
    out = visual_tokens(patch, cls).reshape(2, 17, 5)
    torch.testing.assert_close(out[:, 1:], patch)


def test_visual_tokens_refuses_bad_inputs():
    with pytest.raises(ValueError, match="smaller than the pooled grid"):
        visual_tokens(torch.randn(2, 9, 4), torch.randn(2, 4))  # g = 3 < 4
    with pytest.raises(ValueError, match="not a square grid"):
        visual_tokens(torch.randn(2, 17, 4), torch.randn(2, 4))  # CLS left in
    with pytest.raises(ValueError, match="cls_tokens"):
        visual_tokens(torch.randn(2, 16, 4), torch.randn(3, 4))


def test_pooler_module_matches_function():
    patch, cls = torch.randn(4, 2, 36, 8), torch.randn(4, 2, 8)
    assert torch.equal(VisualTokenPooler()(patch, cls), visual_tokens(patch, cls))


# ----------------------------------------------------------------------------------------------
# DiT head
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("batch", [(), (4,), (2, 3)])
def test_head_shapes_any_leading_dims(batch):
    head = _randomise_zero_init(DiTHead(_small_cfg()))
    x = torch.randn(*batch, 8, 7)
    g = torch.rand(batch)
    tok = torch.randn(*batch, 34, 16)
    task = torch.randint(0, 3, batch)
    v = head(x, g, tok, task)
    assert v.shape == (*batch, 8, 7)
    # Leading dims are only a layout: the flattened batch gives the same numbers.
    flat = head(x.reshape(-1, 8, 7), g.reshape(-1), tok.reshape(-1, 34, 16), task.reshape(-1))
    torch.testing.assert_close(v.reshape(-1, 8, 7), flat)


def test_head_is_zero_at_init_and_prepare_velocity_equals_forward():
    head = DiTHead(_small_cfg())
    args = torch.randn(2, 8, 7), torch.rand(2), torch.randn(2, 34, 16), torch.tensor([0, 2])
    assert torch.count_nonzero(head(*args)) == 0  # AdaLN-zero + zero output layer
    _randomise_zero_init(head)
    ctx = head.prepare(args[2], args[3])
    torch.testing.assert_close(head.velocity(args[0], args[1], ctx), head(*args))


def test_head_uses_every_conditioning_input():
    head = _randomise_zero_init(DiTHead(_small_cfg())).eval()
    x, g, tok, task = torch.randn(1, 8, 7), torch.tensor([0.3]), torch.randn(1, 34, 16), torch.tensor([1])
    v = head(x, g, tok, task)
    assert not torch.allclose(v, head(x, torch.tensor([0.7]), tok, task))  # flow time
    assert not torch.allclose(v, head(x, g, tok, torch.tensor([2])))  # task
    assert not torch.allclose(v, head(x, g, tok + 1.0, task))  # visual tokens
    assert not torch.allclose(v, head(x + 1.0, g, tok, task))  # noisy actions


def test_head_samples_are_independent():
    """No information flows between batch elements (attention is per sample)."""
    head = _randomise_zero_init(DiTHead(_small_cfg())).eval()
    x, g, tok, task = torch.randn(3, 8, 7), torch.rand(3), torch.randn(3, 34, 16), torch.tensor([0, 1, 2])
    v = head(x, g, tok, task)
    x2 = x.clone()
    x2[1] += 5.0
    v2 = head(x2, g, tok, task)
    torch.testing.assert_close(v2[[0, 2]], v[[0, 2]])


def test_head_all_parameters_get_gradients_after_one_step():
    head = DiTHead(_small_cfg())
    opt = torch.optim.SGD(head.parameters(), lr=0.1)
    args = torch.randn(4, 8, 7), torch.rand(4), torch.randn(4, 34, 16), torch.tensor([0, 1, 2, 0])
    target = torch.randn(4, 8, 7)
    for _ in range(3):  # zero-initialised gates/outputs need a step before everything upstream moves
        opt.zero_grad()
        (head(*args) - target).pow(2).mean().backward()
        opt.step()
    missing = [n for n, p in head.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert missing == []


def test_head_rejects_bad_shapes():
    head = DiTHead(_small_cfg())
    with pytest.raises(ValueError, match="tokens must be"):
        head(torch.randn(2, 8, 7), torch.rand(2), torch.randn(2, 30, 16), torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="noisy_actions must be"):
        head(torch.randn(2, 6, 7), torch.rand(2), torch.randn(2, 34, 16), torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="task_id must have"):
        head(torch.randn(2, 8, 7), torch.rand(2), torch.randn(2, 34, 16), torch.tensor([[0], [1]]))
    with pytest.raises(ValueError, match=r"task_id values must be in \[0, 3\)"):
        head(torch.randn(2, 8, 7), torch.rand(2), torch.randn(2, 34, 16), torch.tensor([0, 3]))


def test_config_validation_and_presets():
    with pytest.raises(ValueError, match="multiple of heads"):
        DiTHeadConfig(width=30, heads=4)
    with pytest.raises(ValueError, match="depth=0"):
        DiTHeadConfig(depth=0)
    with pytest.raises(ValueError, match="unknown preset"):
        DiTHeadConfig.preset("huge")
    cpu, paper = DiTHeadConfig.preset("cpu"), DiTHeadConfig.preset("paper")
    assert (cpu.horizon, cpu.action_dim, cpu.num_visual_tokens) == (8, 7, 34)
    assert paper.width > cpu.width and paper.depth > cpu.depth


def test_head_under_cpu_bf16_autocast_matches_fp32():
    # The fast BC step trains under bf16 autocast on CPU; the head's attention then runs in fp32
    # (SDPA's bf16 backward is slow on CPU), and the result stays within bf16 rounding of fp32.
    head = _randomise_zero_init(DiTHead(_small_cfg()))
    args = torch.randn(4, 8, 7), torch.rand(4), torch.randn(4, 34, 16), torch.tensor([0, 1, 2, 0])
    ref = head(*args)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        v = head(*args)
    v.float().pow(2).mean().backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in head.parameters())
    assert (v.float() - ref).norm() / ref.norm() < 0.05


def test_task_id_offset_shifts_the_task_embedding_lookup():
    """A head whose tasks are numbered in a union of suites reads each suite's own ids (0-based)."""
    base = dict(token_dim=16, num_tasks=6, width=32, depth=1, heads=2, num_visual_tokens=3)
    plain, shifted = DiTHead(DiTHeadConfig(**base)), DiTHead(DiTHeadConfig(**base, task_id_offset=4))
    shifted.load_state_dict(plain.state_dict())
    x, g, tok = torch.randn(2, 8, 7), torch.rand(2), torch.randn(2, 3, 16)
    own = torch.tensor([0, 1])
    assert torch.equal(shifted(x, g, tok, own), plain(x, g, tok, own + 4))
    with pytest.raises(ValueError, match="task_id values must be in"):
        shifted(x, g, tok, torch.tensor([0, 2]))  # 2 + 4 is outside the 6 entries
    with pytest.raises(ValueError, match="task_id_offset=-1"):
        DiTHeadConfig(**base, task_id_offset=-1)
