"""Gradient diagnostics: per-loss, per-group norms against autograd by hand;
the hook leaves training untouched (buffers restored, no gradient left)."""
import math
from types import SimpleNamespace

import pytest
import torch
from torch import nn

from iabev_plugin.engine.diagnostics import (GradientDiagnosticsHook,
                                             gradient_norms, module_groups,
                                             summarize)


class Toy(nn.Module):
    def __init__(self):
        super().__init__()
        torch.manual_seed(0)
        self.img_backbone = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4))
        self.depth_net = nn.Module()
        self.depth_net.depth_net = nn.Linear(4, 2)
        self.depth_net.decoders = nn.Linear(4, 2)
        self.bbox_head = nn.Linear(4, 1)
        self.data_preprocessor = lambda data, training: data

    def forward(self, x, mode='loss'):
        f = self.img_backbone(x)
        return dict(loss_depth=self.depth_net.depth_net(f).pow(2).mean()
                    + self.depth_net.decoders(f).pow(2).mean(),
                    loss_heatmap=self.bbox_head(f).pow(2).mean() * 10,
                    num_objects=torch.tensor(3.0))


def _norm(grads):
    return math.sqrt(sum(float(g.pow(2).sum()) for g in grads if g is not None))


def test_norms_equal_autograd_by_hand():
    model = Toy()
    x = torch.randn(8, 3)
    groups = module_groups(model)
    assert list(groups) == ['img_backbone', 'depth_net', 'spm_decoders',
                            'bbox_head']
    rec = gradient_norms(model(x), groups, max_norm=0.5)
    losses = model(x)
    for key in ('loss_depth', 'loss_heatmap'):
        for g, params in groups.items():
            ref = _norm(torch.autograd.grad(losses[key], params,
                                            retain_graph=True,
                                            allow_unused=True))
            assert rec['per_loss'][key][g] == pytest.approx(ref, rel=1e-5)
    assert rec['per_loss']['loss_heatmap']['depth_net'] == 0.0
    assert 'num_objects' not in rec['per_loss']
    total = _norm(torch.autograd.grad(losses['loss_depth'] + losses['loss_heatmap'],
                                      [p for ps in groups.values() for p in ps]))
    assert rec['total_norm'] == pytest.approx(total, rel=1e-5)
    assert rec['clip_factor'] == pytest.approx(min(1.0, 0.5 / total), rel=1e-4)


def test_hook_restores_buffers_and_leaves_no_gradient(tmp_path):
    model = Toy().train()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    optim = SimpleNamespace(clip_grad_kwargs=dict(max_norm=5.0),
                            optim_context=lambda m: torch.enable_grad())
    runner = SimpleNamespace(model=model, optim_wrapper=optim, iter=49,
                             work_dir=str(tmp_path))
    hook = GradientDiagnosticsHook(interval=50)
    hook.after_train_iter(runner, 0, dict(x=torch.randn(8, 3)))
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k]), k       # BN statistics untouched
    assert all(p.grad is None for p in model.parameters())
    runner.iter = 50                              # iteration 51: not measured
    hook.after_train_iter(runner, 0, dict(x=torch.randn(8, 3)))
    assert [r['iter'] for r in hook.history] == [50]
    hook.after_run(runner)
    assert (tmp_path / 'grad_diagnostics.json').is_file()
    s = summarize(hook.history)
    assert s['iterations'] == [50] and 0 < s['mean_clip_factor'] <= 1
    with pytest.raises(ValueError, match='interval'):
        GradientDiagnosticsHook(interval=0)


def test_gradient_alignment_cosines_against_autograd_by_hand():
    from iabev_plugin.engine.diagnostics import gradient_alignment
    model = Toy()
    x = torch.randn(8, 3)

    def losses():
        f = model.img_backbone(x)
        return dict(
            **{'task0.loss_heatmap': model.bbox_head(f).pow(2).mean() * 10,
               'task0.loss_bbox': model.bbox_head(f).abs().mean()},
            loss_abs_depth=model.depth_net.decoders(f).pow(2).mean(),
            # the opposite of the heatmap loss on the backbone: cosine < 0
            loss_rel_depth=-model.bbox_head(f).pow(2).mean(),
            loss_depth=model.depth_net.depth_net(f).sum(),
            num_objects=torch.tensor(3.0))

    # one group whose parameters the losses reach in part (the backbone's
    # BatchNorm and Linear, the head): vectors must line up with zeros
    groups = module_groups(model)
    groups['mixed'] = [model.depth_net.decoders.weight,
                       model.bbox_head.weight]
    rec = gradient_alignment(losses(), groups, max_norm=1.0)
    assert rec['detection_terms'] == ['task0.loss_heatmap', 'task0.loss_bbox']

    def grad(key, group):
        out = losses()
        loss = (out['task0.loss_heatmap'] + out['task0.loss_bbox']
                if key == 'detection' else out[key])
        gs = torch.autograd.grad(loss, groups[group], allow_unused=True)
        return torch.cat([torch.zeros(p.numel()) if g is None else
                          g.reshape(-1) for p, g in zip(groups[group], gs)])

    for group in groups:
        det = grad('detection', group)
        assert math.isclose(rec['norm'][group]['detection'],
                            float(det.norm()), rel_tol=1e-5, abs_tol=1e-9)
        for key in ('loss_abs_depth', 'loss_rel_depth', 'loss_depth'):
            g = grad(key, group)
            assert math.isclose(rec['norm'][group][key], float(g.norm()),
                                rel_tol=1e-5, abs_tol=1e-9)
            cos = rec['cosine'][group][key]
            if float(g.norm()) == 0 or float(det.norm()) == 0:
                assert cos is None, (group, key)
            else:
                want = float(torch.dot(det, g) / (det.norm() * g.norm()))
                assert math.isclose(cos, want, rel_tol=1e-4, abs_tol=1e-6)
    # the decoders are not shared with the head: no cosine there
    assert rec['cosine']['spm_decoders']['loss_abs_depth'] is None
    assert rec['cosine']['bbox_head']['loss_rel_depth'] < -0.5
    assert rec['clip_factor'] < 1.0
    with pytest.raises(ValueError, match='no detection loss'):
        gradient_alignment(dict(loss_depth=losses()['loss_depth']), groups)


@pytest.mark.parametrize('first_iter, measured', [(True, [1, 4]), (False, [4])])
def test_hook_first_iteration_is_a_switch(tmp_path, first_iter, measured):
    model = Toy().train()
    optim = SimpleNamespace(clip_grad_kwargs=None,
                            optim_context=lambda m: torch.enable_grad())
    runner = SimpleNamespace(model=model, optim_wrapper=optim, iter=0,
                             work_dir=str(tmp_path))
    hook = GradientDiagnosticsHook(interval=4, first_iter=first_iter)
    for it in range(5):
        runner.iter = it
        hook.after_train_iter(runner, 0, dict(x=torch.randn(8, 3)))
    assert [r['iter'] for r in hook.history] == measured
