"""GlobalBatchNorm1d in one process is BatchNorm1d; the conversion keeps weights and state-dict keys.

Its distributed behaviour (2 gloo ranks) is tested in tests/trainers/test_data_parallel.py.
"""

import pytest
import torch
from torch import nn

from tclewm_rl.modules import make_world_model
from tclewm_rl.modules.sync_batchnorm import GlobalBatchNorm1d, convert_sync_batchnorm


@pytest.mark.parametrize("shape", [(6, 4), (6, 4, 3)])
@pytest.mark.parametrize("momentum", [0.1, None])
def test_single_process_is_batchnorm1d_bit_for_bit(shape, momentum):
    torch.manual_seed(0)
    ref = nn.BatchNorm1d(4, momentum=momentum)
    bn = convert_sync_batchnorm(nn.BatchNorm1d(4, momentum=momentum))
    assert isinstance(bn, GlobalBatchNorm1d)
    for mode in ("train", "train", "eval"):
        ref.train(mode == "train")
        bn.train(mode == "train")
        x = torch.randn(shape) * 3 + 1
        xa, xb = x.clone().requires_grad_(), x.clone().requires_grad_()
        ya, yb = ref(xa), bn(xb)
        assert torch.equal(ya, yb)
        ya.square().sum().backward()
        yb.square().sum().backward()
        assert torch.equal(xa.grad, xb.grad)
    for k, v in ref.state_dict().items():
        assert torch.equal(bn.state_dict()[k], v), k


def test_conversion_of_the_world_model_keeps_its_state(tiny_cfg):
    wm = make_world_model(tiny_cfg)
    before = {k: v.clone() for k, v in wm.state_dict().items()}
    params = [p.data_ptr() for p in wm.parameters()]
    assert convert_sync_batchnorm(wm) is wm
    assert sum(isinstance(m, GlobalBatchNorm1d) for m in wm.modules()) == 2  # encoder + predictor projector
    assert not any(type(m) is nn.BatchNorm1d for m in wm.modules())
    assert [p.data_ptr() for p in wm.parameters()] == params  # the same tensors: an optimiser stays valid
    after = wm.state_dict()
    assert list(after) == list(before) and all(torch.equal(after[k], v) for k, v in before.items())


def test_batchnorm2d_is_refused_not_left_per_rank():
    with pytest.raises(TypeError, match="BatchNorm1d only, got BatchNorm2d"):
        convert_sync_batchnorm(nn.Sequential(nn.Conv2d(3, 4, 1), nn.BatchNorm2d(4)))
