"""AutocastOptimWrapper: bfloat16 forward on CPU, float32 master weights."""
import pytest
import torch
from mmengine.model import BaseModel
from mmengine.registry import DefaultScope
from torch import nn

import iabev_plugin  # noqa: F401
from iabev_plugin.engine import AutocastOptimWrapper
from iabev_plugin.registry import OPTIM_WRAPPERS


class ConvRegressor(BaseModel):
    """conv -> BN -> ReLU -> pooled linear; records the conv output dtype."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 8, 3, padding=1)
        self.bn = nn.BatchNorm2d(8)
        self.fc = nn.Linear(8, 1)
        self.seen_dtypes = []

    def forward(self, inputs, data_samples=None, mode='loss'):
        x = self.conv(inputs)
        self.seen_dtypes.append(x.dtype)
        pred = self.fc(torch.relu(self.bn(x)).mean((2, 3))).squeeze(1)
        return dict(loss=((pred.float() - data_samples) ** 2).mean())


def _step_all(model, wrapper, x, y, steps):
    losses = []
    for _ in range(steps):
        out = model.train_step(dict(inputs=x, data_samples=y), wrapper)
        losses.append(out['loss'].item())
    return losses


def test_bf16_forward_float32_weights_and_loss_falls():
    torch.manual_seed(0)
    model = ConvRegressor()
    with DefaultScope.overwrite_default_scope('iabev'):
        wrapper = OPTIM_WRAPPERS.build(dict(
            type='AutocastOptimWrapper', dtype='bfloat16',
            optimizer=torch.optim.Adam(model.parameters(), lr=1e-2),
            clip_grad=dict(max_norm=10)))
    assert isinstance(wrapper, AutocastOptimWrapper)
    x, y = torch.randn(8, 3, 12, 12), torch.linspace(-1, 1, 8)
    losses = _step_all(model, wrapper, x, y, 60)
    assert set(model.seen_dtypes) == {torch.bfloat16}
    assert all(p.dtype == torch.float32 for p in model.parameters())
    assert all(torch.isfinite(torch.tensor(losses)))
    assert losses[-1] < 0.3 * losses[0], losses
    # outside optim_context (e.g. the test loop) the forward is float32
    model.seen_dtypes.clear()
    model(x, y)
    assert model.seen_dtypes == [torch.float32]


def test_disabled_is_plain_float32_and_bad_dtype_is_refused():
    torch.manual_seed(0)
    model = ConvRegressor()
    wrapper = AutocastOptimWrapper(
        enabled=False, optimizer=torch.optim.SGD(model.parameters(), lr=0.1))
    _step_all(model, wrapper, torch.randn(4, 3, 8, 8), torch.zeros(4), 2)
    assert set(model.seen_dtypes) == {torch.float32}
    with pytest.raises(ValueError, match='float16 needs loss scaling'):
        AutocastOptimWrapper(dtype='float16',
                             optimizer=torch.optim.SGD(model.parameters(), lr=1))
