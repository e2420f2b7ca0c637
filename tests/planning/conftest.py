"""A toy latent dynamics with a known optimum, and a small real predictor, for the planning tests."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from tclewm_rl.modules import AdaLNZeroBlock, PredictorConfig, make_predictor


class ToyIntegrator(nn.Module):
    """z_{t+1} = z_t + gain · a_t (D = A): the planning interface of the predictor on a toy whose
    optimum is known in closed form. The "modulation" cached per action is the action itself."""

    def __init__(self, dim: int = 4, gain: float = 0.5, history: int = 2) -> None:
        super().__init__()
        self.history, self.latent_dim, self.action_dim = history, dim, dim
        self.modulation_shape = (dim,)
        self.gain = gain

    def action_modulations(self, action: torch.Tensor) -> torch.Tensor:
        return action.clone()

    def predict_next(self, latent, modulation, num_valid=None) -> torch.Tensor:
        return latent[..., -1, :] + self.gain * modulation[..., -1, :]


@pytest.fixture
def toy():
    return ToyIntegrator()


def open_gates(module: nn.Module, seed: int = 0, std: float = 0.3) -> nn.Module:
    """Random AdaLN-zero gate weights (what training does; zero gates hide the action path)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, AdaLNZeroBlock):
                lin = m.modulation[-1]
                lin.weight.copy_(torch.randn(lin.weight.shape, generator=g) * std)
                lin.bias.copy_(torch.randn(lin.bias.shape, generator=g) * std)
    return module


@pytest.fixture
def small_predictor():
    torch.manual_seed(0)
    cfg = PredictorConfig(depth=2, heads=2, dim_head=8, mlp_dim=32, proj_hidden=32, dropout=0.1)
    return open_gates(make_predictor(cfg, latent_dim=16)).eval()
