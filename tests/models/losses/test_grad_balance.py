"""GradientBalance: identity forward; the instance gradient rescaled to
ratio x the running detection-gradient norm (issue 20, part 2)."""
import math

import pytest
import torch

from iabev_plugin.models.losses import GradientBalance


def _step(bal, w, det_scale, inst_scale):
    """One backward of det_scale * <det, 1> + inst_scale * |inst|^2 / 2 on a
    shared leaf ``w``: returns w's gradient and the two branches' own."""
    w = w.clone().requires_grad_()
    det_in = w.view_as(w)                  # detection's own node
    inst = bal(w, det_in)
    loss = det_scale * det_in.sum() + inst_scale * 0.5 * (inst ** 2).sum()
    loss.backward()
    return w.grad


def test_rescales_the_instance_gradient_to_ratio_times_detection():
    torch.manual_seed(0)
    w = torch.randn(50)
    bal = GradientBalance(ratio=0.5, momentum=1.0).train()
    det_norm = 3.0 * math.sqrt(50)          # |grad of 3 * sum(w)|
    # step 1: no measurement yet -> unscaled
    g = _step(bal, w, 3.0, 40.0)
    torch.testing.assert_close(g, 3.0 + 40.0 * w)
    assert math.isclose(float(bal.det_norm), det_norm, rel_tol=1e-6)
    assert math.isclose(bal.last_instance_norm, 40.0 * float(w.norm()),
                        rel_tol=1e-6)
    # step 2: the instance part now has norm 0.5 * det_norm, same direction
    g = _step(bal, w, 3.0, 40.0)
    inst = g - 3.0
    assert math.isclose(float(inst.norm()), 0.5 * det_norm, rel_tol=1e-5)
    torch.testing.assert_close(inst / inst.norm(), w / w.norm())
    # the moving average: momentum 0.25 after a detection norm change
    bal2 = GradientBalance(ratio=1.0, momentum=0.25).train()
    _step(bal2, w, 2.0, 1.0)
    _step(bal2, w, 6.0, 1.0)
    want = 0.75 * 2.0 * math.sqrt(50) + 0.25 * 6.0 * math.sqrt(50)
    assert math.isclose(float(bal2.det_norm), want, rel_tol=1e-6)


def test_identity_in_eval_and_bad_input():
    bal = GradientBalance().eval()
    x = torch.randn(4, requires_grad=True)
    assert bal(x, x * 1) is x
    with pytest.raises(ValueError, match='different tensors'):
        GradientBalance().train()(x, x)
    with pytest.raises(ValueError, match='ratio'):
        GradientBalance(ratio=0.0)
