"""StructuralPriorsDepthNet (SPM): 'shared' == DepthNet bit for bit, the
gathered per-object decoder against a dense conv over a map holding only that
object's gated features, locality of boxes and groups, 'parallel' == the mean
of the decoders, zero objects, validation, and a tiny fit where object depth
depends on box height per group."""
import pytest
import torch
import torch.nn.functional as F

import iabev_plugin.models  # noqa: F401  (registers the models)
from iabev_plugin.structures.object_pixels import ObjectPixels
from iabev_plugin.registry import MODELS

B, N, C_IN, MID, CTX, D, H, W, G = 1, 2, 6, 8, 3, 5, 5, 6, 3
STRIDE = 16


@pytest.fixture(autouse=True, scope='module')
def _one_thread(suite_threads):
    """Tiny tensors: more threads only spin on the shared cores (16x slower)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(suite_threads)
    yield
    torch.set_num_threads(threads)


def _depth_cfg(**kw):
    return dict(type='DepthNet', in_channels=C_IN, mid_channels=MID,
                context_channels=CTX, depth_channels=D, **kw)


def _spm(mode='category', seed=0, randomise=True, **kw):
    torch.manual_seed(seed)
    net = MODELS.build(dict(type='iabev.StructuralPriorsDepthNet',
                            depth_net=_depth_cfg(), num_groups=G,
                            decoder_mode=mode, **kw))
    if randomise and net.decoders is not None:  # leave the zero init
        g = torch.Generator().manual_seed(seed + 1)
        with torch.no_grad():
            for p in net.decoders.parameters():
                p.copy_(torch.randn(p.shape, generator=g) * 0.5)
    return net.eval()


def _inputs(seed=1):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B * N, C_IN, H, W, generator=g),
            torch.randn(B, N, 27, generator=g))


def _rect(y0, y1, x0, x1):
    return [(y, x) for y in range(y0, y1) for x in range(x0, x1)]


# (image, group, (box h, box w), cells): A and B touch and share group 0, C
# (group 1) touches A from below, D sits in a corner, E has no pixels.
OBJECTS = [(0, 0, (0.30, 0.20), _rect(1, 3, 1, 3)),   # A
           (0, 0, (0.50, 0.40), _rect(1, 3, 3, 5)),   # B
           (0, 1, (0.20, 0.60), _rect(3, 5, 0, 2)),   # C
           (1, 2, (0.70, 0.10), _rect(0, 2, 5, 6)),   # D
           (1, 1, (0.40, 0.40), []),                  # E (no pixel)
           (1, 0, (0.25, 0.35), _rect(3, 5, 2, 5))]   # F


def _objects(objs=OBJECTS, num_images=B * N, hw=(H, W)):
    pix, oid = [], []
    for o, (img, _, _, cells) in enumerate(objs):
        for y, x in cells:
            pix.append(img * hw[0] * hw[1] + y * hw[1] + x)
            oid.append(o)
    n = len(objs)
    long = lambda v: torch.tensor(v, dtype=torch.long)  # noqa: E731
    return ObjectPixels(
        num_images, hw, STRIDE, pixel_index=long(pix), object_id=long(oid),
        image_index=long([o[0] for o in objs]), label=long([0] * n),
        group=long([o[1] for o in objs]),
        box_hw=torch.tensor([o[2] for o in objs], dtype=torch.float32).view(n, 2),
        box=torch.zeros(n, 4), score=torch.ones(n), gt_index=long([-1] * n))


def _ref_gate(dec, box_hw):
    """(C,) SE gate written out: sigmoid(W2 relu(W1 Linear(b) + b1) + b2)."""
    e = (F.linear(box_hw, dec.box_embed.weight, dec.box_embed.bias)
         if dec.use_box_embedding else dec.group_embed)
    e = F.relu(F.linear(e, dec.se_reduce.weight, dec.se_reduce.bias))
    return torch.sigmoid(F.linear(e, dec.se_expand.weight, dec.se_expand.bias))


def _ref_decode(dec, feat_img, cells, box_hw):
    """Dense reference: conv over a map that holds only this object's gated
    features (zero elsewhere), read at the object's cells -> (len(cells), D)."""
    k = dec.kernel_size
    ys = torch.tensor([c[0] for c in cells])
    xs = torch.tensor([c[1] for c in cells])
    dense = torch.zeros_like(feat_img)[None]
    dense[0][:, ys, xs] = feat_img[:, ys, xs] * _ref_gate(dec, box_hw)[:, None]
    out = F.conv2d(dense, dec.conv.weight, dec.conv.bias, padding=k // 2)
    if dec.conv_out is not None:
        out = F.conv2d(F.relu(out), dec.conv_out.weight, dec.conv_out.bias)
    return out[0][:, ys, xs].T


def _reference(net, x, m, objs=OBJECTS, decoders=None):
    """Expected depth logits: shared, object cells replaced per object."""
    trunk = net.depth_net.forward_features(x, m)
    feat = trunk['depth_feat']
    ref = net.depth_net.depth_logit_conv(feat).clone()
    for img, group, box_hw, cells in objs:
        if not cells:
            continue
        box_hw = torch.tensor(box_hw)
        decs = [net.decoders[group]] if decoders is None else decoders
        delta = torch.stack([_ref_decode(d, feat[img], cells, box_hw)
                             for d in decs]).mean(0)
        for (y, x_), row in zip(cells, delta):
            ref[img, :, y, x_] = ref[img, :, y, x_] * net.residual + row
    return ref


def _cells_mask(objs=OBJECTS):
    mask = torch.zeros(B * N, H, W, dtype=torch.bool)
    for img, _, _, cells in objs:
        for y, x in cells:
            mask[img, y, x] = True
    return mask


def test_shared_mode_equals_depthnet_bitwise():
    torch.manual_seed(0)
    depth_net = MODELS.build(_depth_cfg())
    x, m = _inputs()
    for mode in ('shared', 'category', 'parallel'):
        # 'category'/'parallel' untrained: zero-init residual decoders
        net = _spm(mode, seed=3, randomise=False)
        net.depth_net.load_state_dict(depth_net.state_dict())
        for train in (False, True):
            depth_net.train(train)
            net.train(train)
            with torch.no_grad():
                torch.manual_seed(7)  # same dropout draw in train mode
                ref = depth_net(x, m)
                torch.manual_seed(7)
                out = net(x, m, _objects())
            # bitwise by construction: the same DepthNet kernels on the same
            # input, and SPM adds exact zeros (zero-init residuals)
            assert torch.equal(out['depth_logits'], ref['depth_logits']), mode
            assert torch.equal(out['context'], ref['context']), mode
    assert net.depth_channels == D and net.context_channels == CTX


def test_zero_init_survives_a_blanket_conv_init():
    torch.manual_seed(0)
    net = MODELS.build(dict(
        type='StructuralPriorsDepthNet', depth_net=_depth_cfg(), num_groups=G,
        decoder_channels=4, init_cfg=dict(type='Kaiming', layer=['Conv2d', 'Linear'])))
    net.init_weights()
    for dec in net.decoders:
        assert dec.conv.weight.abs().sum() > 0       # re-initialised
        assert not dec.conv_out.weight.any() and not dec.conv_out.bias.any()
    x, m = _inputs()
    net.eval()
    with torch.no_grad():
        assert torch.equal(net(x, m, _objects())['depth_logits'],
                           net.depth_net(x, m)['depth_logits'])


@pytest.mark.parametrize('kernel_size,hidden', [(3, None), (1, None), (3, 4)])
def test_category_matches_dense_reference(kernel_size, hidden):
    net = _spm('category', kernel_size=kernel_size, decoder_channels=hidden)
    x, m = _inputs()
    objs = _objects()
    with torch.no_grad():
        out = net(x, m, objs)
        ref = _reference(net, x, m)
        shared = net.depth_net(x, m)['depth_logits']
    torch.testing.assert_close(out['depth_logits'], ref, rtol=1e-5, atol=1e-5)
    # background = shared logits exactly (copied, the same DepthNet call:
    # bitwise by construction); object cells really changed
    bg = ~_cells_mask()
    assert torch.equal(out['depth_logits'].permute(0, 2, 3, 1)[bg],
                       shared.permute(0, 2, 3, 1)[bg])
    fg_change = (out['depth_logits'] - shared).abs().permute(0, 2, 3, 1)[~bg]
    assert (fg_change.amax(1) > 1e-3).all()
    # object_logits are the merged logits at pixel_index
    flat = out['depth_logits'].permute(0, 2, 3, 1).reshape(-1, D)
    assert torch.equal(out['object_logits'], flat[objs.pixel_index])
    assert out['depth_logits'].shape == (B * N, D, H, W)
    assert out['context'].shape == (B * N, CTX, H, W)


def test_literal_decoder_without_residual():
    net = _spm('category', residual=False)
    x, m = _inputs()
    with torch.no_grad():
        out = net(x, m, _objects())['depth_logits']
        ref = _reference(net, x, m)  # residual=False: shared dropped
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)


def test_box_change_moves_only_that_object():
    net = _spm('category')
    x, m = _inputs()
    objs = _objects()
    with torch.no_grad():
        base = net(x, m, objs)['depth_logits']
        objs.box_hw[0] = torch.tensor([0.9, 0.05])  # object A
        moved = net(x, m, objs)['depth_logits']
    changed = (moved - base).abs().amax(1) > 0           # (B*N, H, W)
    assert torch.equal(changed, _cells_mask(OBJECTS[:1]))  # B touches A: unmoved


def test_object_uses_only_its_group_decoder():
    net = _spm('category').train()
    x, m = _inputs()
    objs = _objects([o for o in OBJECTS if o[1] != 2])   # no group-2 object
    out = net(x, m, objs)
    group0 = objs.group[objs.object_id] == 0
    out['object_logits'][group0].square().sum().backward()
    grads = [torch.cat([p.grad.flatten() for p in dec.parameters()])
             for dec in net.decoders]
    assert grads[0].abs().sum() > 0
    assert torch.equal(grads[1], torch.zeros_like(grads[1]))  # present, unused
    assert torch.equal(grads[2], torch.zeros_like(grads[2]))  # absent group
    # and the forward value of group-0 pixels ignores decoders 1 and 2
    net.eval()
    with torch.no_grad():
        before = net(x, m, objs)['object_logits'][group0]
        for dec in net.decoders[1:]:
            for p in dec.parameters():
                p.add_(1.0)
        after = net(x, m, objs)['object_logits'][group0]
    assert torch.equal(before, after)


def test_absent_group_gets_zero_not_missing_gradients():
    net = _spm('category').train()
    x, m = _inputs()
    out = net(x, m, _objects([o for o in OBJECTS if o[1] != 2]))
    (out['depth_logits'].square().mean() + out['context'].mean()).backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name  # DDP without find_unused_parameters
    assert all(torch.equal(p.grad, torch.zeros_like(p.grad))
               for p in net.decoders[2].parameters())
    assert all(p.grad.abs().sum() > 0 for p in net.decoders[1].parameters())


@pytest.mark.parametrize('kernel_size', [3, 1])
def test_parallel_is_mean_of_all_decoders(kernel_size):
    net = _spm('parallel', kernel_size=kernel_size)
    x, m = _inputs()
    with torch.no_grad():
        out = net(x, m, _objects())['depth_logits']
        ref = _reference(net, x, m, decoders=list(net.decoders))
        one = _reference(net, x, m)  # category routing differs
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    assert (out - one).abs().max() > 1e-3


def test_without_box_embedding_gate_is_per_group_constant():
    net = _spm('category', use_box_embedding=False)
    assert not any('box_embed' in n for n, _ in net.named_parameters())
    x, m = _inputs()
    objs = _objects()
    with torch.no_grad():
        out = net(x, m, objs)['depth_logits']
        torch.testing.assert_close(out, _reference(net, x, m), rtol=1e-5,
                                   atol=1e-5)
        objs.box_hw.uniform_(0.1, 0.9)
        # the same module on the same input (box_hw unread): bitwise
        assert torch.equal(net(x, m, objs)['depth_logits'], out)


@pytest.mark.parametrize('mode', ['category', 'parallel', 'shared'])
def test_zero_objects_equal_shared_with_finite_gradients(mode):
    net = _spm(mode).train()
    x, m = _inputs()
    no_pixels = _objects([(0, 1, (0.3, 0.3), []), (1, 2, (0.5, 0.2), [])])
    for objs in (None, ObjectPixels.empty(B * N, (H, W), STRIDE), no_pixels):
        net.zero_grad()
        torch.manual_seed(5)
        out = net(x, m, objs)
        torch.manual_seed(5)
        shared = net.depth_net(x, m)
        # no object pixel: SPM returns the DepthNet call itself (bitwise)
        assert torch.equal(out['depth_logits'], shared['depth_logits'])
        assert out['object_logits'].shape == (0, D)
        out['depth_logits'].log_softmax(1).mean().backward()
        for name, p in net.named_parameters():
            if p.grad is not None:
                assert torch.isfinite(p.grad).all(), name
        if net.decoders is not None:
            assert all(p.grad is not None and not p.grad.any()
                       for p in net.decoders.parameters())


def test_bad_configs_and_objects():
    with pytest.raises(ValueError, match='decoder_mode'):
        _spm('grouped')
    with pytest.raises(ValueError, match='kernel_size'):
        _spm(kernel_size=2)
    net = _spm()
    x, m = _inputs()
    with pytest.raises(ValueError, match='num_images'):
        net(x, m, _objects(num_images=3))
    with pytest.raises(ValueError, match='feat_hw'):
        net(x, m, _objects(hw=(H, W + 1)))
    with pytest.raises(ValueError, match='group'):
        net(x, m, _objects([(0, G, (0.3, 0.3), [(0, 0)])]))
    with pytest.raises(ValueError, match='another image'):
        bad = _objects([(0, 0, (0.3, 0.3), [(0, 0)])])
        bad.image_index[0] = 1
        net(x, m, bad)


# ---------------------------------------------------------------- tiny fit
FIT_GROUPS, FIT_D, FIT_IMAGES, FIT_HW, FIT_MID = 3, 16, 8, (8, 8), 16
FIT_K = (2.0, 3.0, 4.0)        # depth = k_g / box_h (m), per group
FIT_DMIN = 2.0                 # bin b covers [2 + b, 3 + b) m
FIT_SLOTS = ((1, 1), (1, 5), (5, 1), (5, 5))   # 2x2 objects, group = slot % G
FIT_STEPS, FIT_LR = 120, 1e-2


def _fit_batch(seed=1):
    """Every image has the same features (group one-hot at the same slots);
    only the box heights (hence depths) differ, so only the box input can
    tell the objects apart."""
    g = torch.Generator().manual_seed(seed)
    h, w = FIT_HW
    x = torch.zeros(FIT_IMAGES, C_IN, h, w)
    x[:, FIT_GROUPS] = 1.0                                  # background
    target = torch.full((FIT_IMAGES, h, w), FIT_D - 1, dtype=torch.long)
    objs = []
    for i in range(FIT_IMAGES):
        for s, (y0, x0) in enumerate(FIT_SLOTS):
            grp = s % FIT_GROUPS
            box_h = 0.25 + 0.75 * float(torch.rand(1, generator=g))
            b = min(int(FIT_K[grp] / box_h - FIT_DMIN), FIT_D - 1)
            cells = _rect(y0, y0 + 2, x0, x0 + 2)
            for y, x_ in cells:
                x[i, :, y, x_] = 0.0
                x[i, grp, y, x_] = 1.0
                target[i, y, x_] = b
            objs.append((i, grp, (box_h, 0.3), cells))
    mlp_input = torch.zeros(FIT_IMAGES // 2, 2, 27)
    return x, mlp_input, _objects(objs, FIT_IMAGES, FIT_HW), target


def _fit(mode, steps=FIT_STEPS, **kw):
    """Object-pixel CE after ``steps`` Adam steps on the fixed batch."""
    torch.manual_seed(0)
    net = MODELS.build(dict(
        type='StructuralPriorsDepthNet', num_groups=FIT_GROUPS, decoder_mode=mode,
        depth_net=dict(type='DepthNet', in_channels=C_IN, mid_channels=FIT_MID,
                       context_channels=2, depth_channels=FIT_D, aspp_dropout=0.0),
        **kw))
    x, m, objs, target = _fit_batch()
    obj_target = target.view(-1)[objs.pixel_index]
    opt = torch.optim.Adam(net.parameters(), lr=FIT_LR)
    for _ in range(steps):
        loss = F.cross_entropy(net(x, m, objs)['depth_logits'], target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return F.cross_entropy(net(x, m, objs)['object_logits'], obj_target).item()


@pytest.mark.main_pass_only(reason='a training trend: its margin dwarfs '
                            'kernel rounding; the AVX2 / thread passes '
                            'add nothing')
def test_box_embedding_fits_box_dependent_depth_better_than_shared():
    shared, spm = _fit('shared'), _fit('category')
    no_box = _fit('category', use_box_embedding=False)
    # identical inputs with different targets: 'shared' is stuck near the
    # entropy of the per-slot targets (~1.26); SPM reads the box height (~0.2)
    assert spm < 0.5 * shared, (spm, shared)
    # the gain is the box input's: without it the decoders see what shared sees
    assert no_box > 0.9 * shared, (no_box, shared)


@pytest.mark.parametrize('mode', ['category', 'parallel'])
def test_gradients_match_dense_reference(mode):
    """The patch gather (index_select of channels-last rows) back-propagates
    the dense reference's gradients into the input and every parameter."""
    net = _spm(mode)
    net.eval()                                  # no dropout / BN batch stats
    x, m = _inputs()
    x.requires_grad_(True)
    decs = list(net.decoders) if mode == 'parallel' else None
    w = torch.randn(B * N, D, H, W, generator=torch.Generator().manual_seed(5))
    params = [p for p in net.parameters() if p.requires_grad]
    out = net(x, m, _objects())['depth_logits']
    grads = torch.autograd.grad((out * w).sum(), [x] + params,
                                allow_unused=True)
    ref = _reference(net, x, m, decoders=decs)
    grads_ref = torch.autograd.grad((ref * w).sum(), [x] + params,
                                    allow_unused=True)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    for a, b in zip(grads, grads_ref):
        if a is None or b is None:
            assert (a is None or not a.any()) and (b is None or not b.any())
            continue
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


# ---------------------------- instance_grad_stop (issue 20, part 2) --
@pytest.mark.parametrize('stop', ['input', 'trunk'])
def test_instance_grad_stop_same_values_gradient_stops(stop):
    net = _spm(instance_grad_stop=stop)
    ref = _spm()
    ref.load_state_dict(net.state_dict())
    x, m = _inputs()
    x.requires_grad_()
    objects = _objects()
    out = net(x, m, objects)
    want = ref(x, m, objects)
    # the same values as the forward pass's logits
    torch.testing.assert_close(out['instance_logits'], out['depth_logits'])
    torch.testing.assert_close(out['depth_logits'], want['depth_logits'])
    # a loss on the instance logits reaches the decoders but not the input
    # (nor, with 'trunk', the depth net's trunk)
    w = torch.randn(out['instance_logits'].shape)
    (out['instance_logits'] * w).sum().backward()
    assert x.grad is None
    for name, p in net.named_parameters():
        g = p.grad
        touched = g is not None and float(g.abs().sum()) > 0
        if name.startswith('decoders.') and 'conv' in name:
            assert touched, name
        if stop == 'trunk' and name.startswith('depth_net.') and \
                'depth_conv' not in name:
            assert not touched, name
    # the ordinary logits still carry the whole gradient
    net.zero_grad()
    (out['depth_logits'] * w).sum().backward()
    assert x.grad is not None and float(x.grad.abs().sum()) > 0
    # no extra output without gradients, or with the switch off
    with torch.no_grad():
        assert 'instance_logits' not in net(x, m, objects)
    assert 'instance_logits' not in want
    with pytest.raises(ValueError, match='instance_grad_stop'):
        _spm(instance_grad_stop='backbone')
