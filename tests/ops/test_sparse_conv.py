"""Submanifold sparse 3D convolution against a dense conv3d of the densified
volume (same weights), gradcheck, empty inputs, and the optional spconv
backend."""
import pytest
import torch
import torch.nn.functional as F

from iabev_plugin.ops.sparse_conv import (ColumnRulebook, Rulebook,
                                          SparseSites, SubMConv3d,
                                          spconv_available,
                                          submanifold_conv3d)

SPATIAL = (5, 6, 7)
BATCH = 2


@pytest.fixture(autouse=True, scope='module')
def _one_thread(suite_threads):
    """Tiny tensors: more threads only spin on the shared cores (OpenMP
    barriers make small index_add_ calls 100x slower under load)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(suite_threads)
    yield
    torch.set_num_threads(threads)


def _random_sites(density=0.35, seed=0):
    g = torch.Generator().manual_seed(seed)
    mask = torch.rand((BATCH,) + SPATIAL, generator=g) < density
    # shuffle the site order: the rulebook must not rely on sorted input
    coords = mask.nonzero()
    coords = coords[torch.randperm(len(coords), generator=g)]
    return SparseSites(coords, SPATIAL, BATCH)


def _column_sites(seed=0):
    g = torch.Generator().manual_seed(seed)
    cols = (torch.rand(BATCH, *SPATIAL[1:], generator=g) < 0.5).nonzero()
    cols = cols[torch.randperm(len(cols), generator=g)]
    return SparseSites.from_columns(cols, SPATIAL[0], SPATIAL[1:], BATCH)


def _dense_reference(features, sites, weight, bias, dilation):
    """Densify by explicit loops, F.conv3d, read back at the sites."""
    vol = torch.zeros((BATCH, features.shape[1]) + SPATIAL,
                      dtype=features.dtype)
    for i, (b, z, y, x) in enumerate(sites.coords.tolist()):
        vol[b, :, z, y, x] = features[i]
    pad = tuple(k // 2 * d for k, d in zip(weight.shape[2:], dilation))
    out = F.conv3d(vol, weight, bias, padding=pad, dilation=dilation)
    b, z, y, x = sites.coords.unbind(1)
    return out[b, :, z, y, x]


@pytest.mark.parametrize('kernel, dilation', [
    ((3, 3, 3), (1, 1, 1)), ((3, 1, 5), (1, 1, 1)), ((3, 3, 3), (2, 1, 2))])
@pytest.mark.parametrize('layout', ['random', 'columns'])
def test_matches_dense_conv3d(kernel, dilation, layout):
    sites = _random_sites() if layout == 'random' else _column_sites()
    g = torch.Generator().manual_seed(3)
    feats = torch.randn(sites.num_sites, 4, generator=g, requires_grad=True)
    conv = SubMConv3d(4, 6, kernel, dilation=dilation)
    out = conv(feats, sites)
    ref = _dense_reference(feats, sites, conv.weight, conv.bias, dilation)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-5)
    # gradients of features, weight and bias equal the dense ones
    w = torch.randn(out.shape, generator=g)
    grads = torch.autograd.grad((out * w).sum(),
                                (feats, conv.weight, conv.bias))
    grads_ref = torch.autograd.grad((ref * w).sum(),
                                    (feats, conv.weight, conv.bias))
    for a, b in zip(grads, grads_ref):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-4)
    # the 'dense' backend is the same layer too
    conv.backend = 'dense'
    torch.testing.assert_close(conv(feats, sites), ref, rtol=0, atol=1e-5)


def test_column_rulebook_equals_generic_rulebook():
    sites = _column_sites(seed=4)
    generic = SparseSites(sites.coords, SPATIAL, BATCH)
    rb_col = sites.rulebook((3, 3, 3), (1, 1, 1))
    rb_gen = generic.rulebook((3, 3, 3), (1, 1, 1))
    assert isinstance(rb_col, ColumnRulebook) and type(rb_gen) is Rulebook
    for k in range(27):
        if k == rb_col.center:
            continue
        a = sorted(zip(*(t.tolist() for t in rb_col.pairs(k))))
        b = sorted(zip(*(t.tolist() for t in rb_gen.pairs(k))))
        assert a == b
        assert rb_col.num_pairs(k) == len(a)
    # the compact rulebook stores 2D pairs only
    assert rb_col.nbytes * 4 < rb_gen.nbytes


def test_gradcheck_float64():
    sites = _random_sites(density=0.3, seed=5)
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(sites.num_sites, 2, dtype=torch.float64, generator=g,
                        requires_grad=True)
    weight = torch.randn(3, 2, 3, 3, 3, dtype=torch.float64, generator=g,
                         requires_grad=True)
    bias = torch.randn(3, dtype=torch.float64, generator=g,
                       requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda f, w, b: submanifold_conv3d(f, sites, w, b),
        (feats, weight, bias))


def test_empty_sites_give_empty_output_and_finite_grads():
    sites = SparseSites(torch.zeros(0, 4, dtype=torch.long), SPATIAL, BATCH)
    conv = SubMConv3d(3, 5, 3)
    feats = torch.zeros(0, 3, requires_grad=True)
    out = conv(feats, sites)
    assert out.shape == (0, 5)
    (out.sum() + 0 * conv.weight.sum()).backward()
    assert feats.grad.shape == (0, 3)
    assert torch.isfinite(conv.weight.grad).all()
    col = SparseSites.from_columns(torch.zeros(0, 3, dtype=torch.long), 4,
                                   SPATIAL[1:], BATCH)
    assert conv(torch.zeros(0, 3), col).shape == (0, 5)


def test_bad_input():
    with pytest.raises(ValueError, match='duplicate'):
        SparseSites(torch.tensor([[0, 1, 1, 1], [0, 1, 1, 1]]), SPATIAL, 1)
    with pytest.raises(ValueError, match='expected 0 <='):
        SparseSites(torch.tensor([[0, 5, 0, 0]]), SPATIAL, 1)
    with pytest.raises(ValueError, match='odd'):
        SubMConv3d(2, 2, (3, 2, 3))
    with pytest.raises(ValueError, match='backend'):
        SubMConv3d(2, 2, 3, backend='cuda')
    sites = _random_sites()
    with pytest.raises(ValueError, match='features expected'):
        SubMConv3d(2, 2, 3)(torch.zeros(sites.num_sites + 1, 2), sites)


@pytest.mark.skipif(spconv_available(), reason='spconv is installed')
def test_spconv_backend_missing_raises_import_error():
    with pytest.raises(ImportError, match='pip install spconv'):
        SubMConv3d(2, 2, 3, backend='spconv')


_NO_SPCONV = 'optional spconv 2.x not installed (pip install spconv); the ' \
    'pure-PyTorch backend is tested above'


@pytest.mark.skipif(not spconv_available(), reason=_NO_SPCONV)
@pytest.mark.parametrize('kernel', [(3, 3, 3), (3, 1, 5)])
def test_spconv_backend_matches_torch(kernel):
    sites = _random_sites(seed=7)
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(sites.num_sites, 4, generator=g)
    ours = SubMConv3d(4, 6, kernel)
    theirs = SubMConv3d(4, 6, kernel, backend='spconv')
    theirs.load_state_dict(ours.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(theirs(feats, sites), ours(feats, sites),
                                   rtol=0, atol=1e-5)
    # spconv's CPU build has no backward: refused with a clear message
    with pytest.raises(RuntimeError, match='no CPU backward'):
        theirs(feats.requires_grad_(), sites)


@pytest.mark.skipif(not (spconv_available() and torch.cuda.is_available()),
                    reason=_NO_SPCONV if not spconv_available() else
                    'no CUDA device (spconv has no CPU backward)')
def test_spconv_backend_gradients_match_torch_on_cuda():
    sites = _random_sites(seed=7)
    sites_cuda = SparseSites(sites.coords.cuda(), SPATIAL, BATCH)
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(sites.num_sites, 4, generator=g)
    ours = SubMConv3d(4, 6, 3)
    theirs = SubMConv3d(4, 6, 3, backend='spconv').cuda()
    theirs.load_state_dict(ours.state_dict())
    fa = feats.clone().requires_grad_()
    fb = feats.cuda().requires_grad_()
    a, b = ours(fa, sites), theirs(fb, sites_cuda)
    torch.testing.assert_close(b.cpu(), a, rtol=0, atol=1e-4)
    w = torch.randn(a.shape, generator=g)
    ga = torch.autograd.grad((a * w).sum(), (fa, ours.weight))
    gb = torch.autograd.grad((b * w.cuda()).sum(), (fb, theirs.weight))
    for x, y in zip(ga, gb):
        torch.testing.assert_close(y.cpu(), x, rtol=0, atol=1e-3)


@pytest.mark.parametrize('kernel, dilation', [
    ((3, 3, 3), (1, 1, 1)), ((3, 1, 5), (1, 1, 1)), ((3, 3, 3), (2, 1, 2)),
    ((1, 3, 3), (1, 1, 1)), ((5, 3, 3), (3, 2, 1)), ((3, 3, 3), (6, 1, 1))])
def test_column_path_equals_offset_loop(kernel, dilation):
    """Column sites take the per-2D-offset path (gather whole columns, all kz
    slices in one GEMM, z shifts at the end); it gives the generic
    per-offset gather-GEMM-scatter loop's outputs and gradients (the loop
    differentiated by autograd), including dilations >= Z."""
    from iabev_plugin.ops import sparse_conv
    sites = _column_sites(seed=7)
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(sites.num_sites, 3, generator=g, requires_grad=True)
    weight = torch.randn(5, 3, *kernel, generator=g, requires_grad=True)
    rb = sites.rulebook(kernel, dilation)
    assert isinstance(rb, ColumnRulebook)
    out = submanifold_conv3d(feats, sites, weight, dilation=dilation)
    ref = sparse_conv._subm_forward(feats, weight, rb)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-5)
    w = torch.randn(out.shape, generator=g)
    grads = torch.autograd.grad((out * w).sum(), (feats, weight))
    grads_ref = torch.autograd.grad((ref * w).sum(), (feats, weight))
    for a, b in zip(grads, grads_ref):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-4)
    # only the weight (or only the features) asked for
    gw, = torch.autograd.grad((submanifold_conv3d(
        feats.detach(), sites, weight, dilation=dilation) * w).sum(), weight)
    torch.testing.assert_close(gw, grads_ref[1], rtol=0, atol=1e-4)


def test_column_path_gradcheck_float64():
    sites = _column_sites(seed=5)
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(sites.num_sites, 2, dtype=torch.float64, generator=g,
                        requires_grad=True)
    weight = torch.randn(3, 2, 3, 3, 3, dtype=torch.float64, generator=g,
                         requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda f, w: submanifold_conv3d(f, sites, w, dilation=(2, 1, 1)),
        (feats, weight))


@pytest.mark.parametrize('kernel, dilation', [
    ((3, 3, 3), (1, 1, 1)), ((3, 1, 5), (1, 1, 1)), ((3, 3, 3), (2, 1, 2))])
def test_column_rulebook_lists_every_2d_neighbour_in_order(kernel, dilation):
    """Brute force: for every 2D offset, the (in, out) column pairs are
    exactly the active in-grid neighbours, in increasing output order."""
    sites = _column_sites(seed=3)
    rb = sites.rulebook(kernel, dilation)
    cols = sites._columns.tolist()
    where = {tuple(c): i for i, c in enumerate(cols)}
    ky, kx = kernel[1:]
    k2 = 0
    for dy in range(ky):
        for dx in range(kx):
            oy, ox = (dy - ky // 2) * dilation[1], (dx - kx // 2) * dilation[2]
            expect = [(where[(b, y + oy, x + ox)], i)
                      for i, (b, y, x) in enumerate(cols)
                      if (b, y + oy, x + ox) in where]
            s, e = rb.ptr[k2], rb.ptr[k2 + 1]
            got = list(zip(rb.in_index[s:e].tolist(),
                           rb.out_index[s:e].tolist()))
            assert got == expect, (dy, dx)
            k2 += 1
