"""FlowMatchingBCLoss: maths against a hand-written reference, masking, keys, frozen encoder,
and learning on a tiny synthetic dataset."""

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from tclewm_rl import keys
from tclewm_rl.losses.flow_matching import FlowMatchingBCLoss
from tclewm_rl.modules.dit_policy import DiTHeadConfig
from tclewm_rl.modules.policy import VISUAL_TOKENS, make_bc_policy

H, A = keys.ACTION_CHUNK_LEN, keys.ACTION_DIM


def _cfg(**kw):
    return DiTHeadConfig(**{**dict(token_dim=16, num_tasks=3, width=32, depth=1, heads=2), **kw})


def _policy(**kw):
    mean, std = torch.linspace(-0.1, 0.1, A), torch.linspace(0.2, 0.5, A)
    return make_bc_policy(_cfg(**kw), action_mean=mean, action_std=std)


def _batch(B=6):
    return TensorDict(
        {
            VISUAL_TOKENS: torch.randn(B, 34, 16),
            keys.TASK_ID: torch.randint(0, 3, (B,)),
            keys.ACTION_CHUNK: torch.rand(B, H, A) * 2 - 1,
        },
        [B],
    )


def _randomise(head):
    with torch.no_grad():
        for p in head.parameters():
            p.normal_(0, 0.1)


def test_loss_matches_hand_written_reference():
    policy = _policy()
    _randomise(policy.head)
    loss_fn = FlowMatchingBCLoss(policy)
    td = _batch()
    torch.manual_seed(3)
    out = loss_fn(td)
    # Reference: the same draws in the same order (ξ, then γ), written out from the paper's formula.
    torch.manual_seed(3)
    a = (td[keys.ACTION_CHUNK] - policy.normalizer.mean) / policy.normalizer.std
    xi = torch.randn_like(a)
    gamma = torch.rand(6)
    x = (1 - gamma)[:, None, None] * xi + gamma[:, None, None] * a
    v = policy.head(x, gamma, td[VISUAL_TOKENS], td[keys.TASK_ID])
    ref = ((v - (a - xi)) ** 2).mean()
    torch.testing.assert_close(out["loss_bc"], ref)
    assert set(out.keys()) == set(loss_fn.out_keys)
    assert out["loss_bc"].requires_grad and not out["pred_velocity_rms"].requires_grad


def test_loss_of_a_zero_head_is_target_energy():
    """A fresh head outputs 0 (AdaLN-zero), so the loss equals E‖A − ξ‖² ≈ E‖A‖² + 1 per element."""
    policy = _policy()
    td = _batch(4096)
    out = FlowMatchingBCLoss(policy)(td)
    a = policy.normalizer.normalize(td[keys.ACTION_CHUNK])
    expected = a.pow(2).mean() + 1.0
    assert abs(out["loss_bc"].item() - expected.item()) < 0.05 * expected.item()


def test_pad_mask_excludes_padded_steps_and_set_keys():
    policy = _policy()
    _randomise(policy.head)
    loss_fn = FlowMatchingBCLoss(policy)
    loss_fn.set_keys(action_chunk=("expert", "chunk"), pad_mask="action_is_pad")
    td = _batch()
    td.set(("expert", "chunk"), td.pop(keys.ACTION_CHUNK))
    pad = torch.zeros(6, H, dtype=torch.bool)
    pad[:, 5:] = True
    td.set("action_is_pad", pad)
    assert ("expert", "chunk") in loss_fn.in_keys and "action_is_pad" in loss_fn.in_keys
    torch.manual_seed(0)
    masked = loss_fn(td)["loss_bc"]
    # (Padded actions still enter self-attention as noisy inputs, as in LeRobot's diffusion policy;
    # the data pipeline should pad by repeating the last action.)
    none_fn = FlowMatchingBCLoss(policy, reduction="none")
    none_fn.set_keys(action_chunk=("expert", "chunk"))
    torch.manual_seed(0)
    per_elem = none_fn(td)["loss_bc"]
    assert per_elem.shape == (6, H, A)
    torch.testing.assert_close(masked, per_elem[:, :5].mean())


def test_loss_errors_are_explained():
    loss_fn = FlowMatchingBCLoss(_policy())
    td = _batch()
    del td[keys.ACTION_CHUNK]
    with pytest.raises(KeyError, match="expert chunk"):
        loss_fn(td)
    with pytest.raises(ValueError, match="reduction"):
        FlowMatchingBCLoss(_policy(), reduction="max")


class PatchEncoder(nn.Module):
    def __init__(self, width=16, patch=8):
        super().__init__()
        self.patchify = nn.Conv2d(3, width, patch, stride=patch)
        self.cls = nn.Parameter(torch.randn(width))

    def encode_tokens(self, pixels):
        x = torch.stack([pixels[c].float() / 255.0 for c in keys.CAMERAS], 1)  # [N, V, 3, H, W]
        N, V = x.shape[:2]
        f = self.patchify(x.flatten(0, 1))
        patch = f.flatten(2).transpose(1, 2).reshape(N, V, -1, f.shape[1])
        return patch, patch.mean(2) + self.cls


def test_encoder_gets_no_gradients_through_the_policy_path():
    enc = PatchEncoder()
    enc.requires_grad_(True)  # even if a caller left it trainable, the policy freezes it
    policy = make_bc_policy(_cfg(), action_mean=torch.zeros(A), action_std=torch.ones(A), encoder=enc)
    loss_fn = FlowMatchingBCLoss(policy)
    B = 4
    td = TensorDict(
        {
            keys.PIXELS: {c: torch.randint(0, 256, (B, 3, 32, 32), dtype=torch.uint8) for c in keys.CAMERAS},
            keys.TASK_ID: torch.randint(0, 3, (B,)),
            keys.ACTION_CHUNK: torch.rand(B, H, A) * 2 - 1,
        },
        [B],
    )
    before = {k: v.clone() for k, v in enc.state_dict().items()}
    opt = torch.optim.AdamW([p for p in loss_fn.parameters() if p.requires_grad], lr=1e-2)
    for _ in range(2):
        opt.zero_grad()
        loss_fn(td)["loss_bc"].backward()
        opt.step()
    assert all(p.grad is None for p in enc.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.head.parameters())
    assert all(torch.equal(before[k], v) for k, v in enc.state_dict().items())
    trainable = {id(p) for p in loss_fn.parameters() if p.requires_grad}
    assert trainable == {id(p) for p in policy.head.parameters()}


def test_loss_decreases_and_policy_learns_a_token_dependent_chunk():
    """Actions are a deterministic function of the visual tokens and the task; after 200
    steps the flow loss falls well below its start, and sampled chunks land near the expert's."""
    torch.manual_seed(0)
    N, C = 16, 16
    tokens = torch.randn(N, 34, C)
    task = torch.randint(0, 3, (N,))
    proj = torch.randn(C, H * A) / C**0.5
    chunk = torch.tanh(tokens[:, 0] @ proj).reshape(N, H, A) * 0.8
    chunk[..., 6] = torch.where(task[:, None] == 1, 1.0, -1.0)  # gripper set by the task
    data = TensorDict({VISUAL_TOKENS: tokens, keys.TASK_ID: task, keys.ACTION_CHUNK: chunk}, [N])
    mean, std = chunk.reshape(-1, A).mean(0), chunk.reshape(-1, A).std(0)
    policy = make_bc_policy(_cfg(width=64, depth=2, heads=4), action_mean=mean, action_std=std)
    loss_fn = FlowMatchingBCLoss(policy)
    opt = torch.optim.AdamW(loss_fn.parameters(), lr=3e-3)

    def sample_error():
        policy.eval()
        torch.manual_seed(1)
        pred = policy(data.select(VISUAL_TOKENS, keys.TASK_ID).clone())[keys.ACTION_CHUNK]
        policy.train()
        return (pred - chunk).abs().mean().item()

    err0 = sample_error()
    losses = []
    for _ in range(200):
        idx = torch.randint(0, N, (16,))
        loss = loss_fn(data[idx])["loss_bc"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    first, last = sum(losses[:20]) / 20, sum(losses[-20:]) / 20
    assert last < 0.35 * first, (first, last)
    err1 = sample_error()
    assert err1 < 0.3 * err0, (err0, err1)


def test_diagnostics_split_by_flow_time():
    policy = _policy()
    _randomise(policy.head)
    td = _batch(64)
    torch.manual_seed(5)
    out = FlowMatchingBCLoss(policy, reduction="none")(td)
    torch.manual_seed(5)
    a = policy.normalizer.normalize(td[keys.ACTION_CHUNK])
    _ = torch.randn_like(a)
    gamma = torch.rand(64)
    per_sample = out["loss_bc"].detach().mean(dim=(-2, -1))
    torch.testing.assert_close(out["velocity_mse_low_gamma"], per_sample[gamma < 0.5].mean())
    torch.testing.assert_close(out["velocity_mse_high_gamma"], per_sample[gamma >= 0.5].mean())
