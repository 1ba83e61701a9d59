"""SelfBoostingStereo on stereo features rendered from textured planes seen
from two known poses, plus gradients, empty inputs and the dense baseline."""
import math

import numpy as np
import pytest
import torch

from iabev_plugin.structures.object_pixels import ObjectPixels
from iabev_plugin.models.depth.self_boosting_stereo import (
    SelfBoostingStereo, add_stereo_logits, hypotheses_to_bins,
    scatter_object_pixels)
from iabev_plugin.structures.camera_geometry import BatchCameraGeometry
from iabev_plugin.ops.sparse_conv import spconv_available
from iabev_plugin.registry import MODELS

# ------------------------------------------------------------------ scene --
# Original 320x192 image, resize 0.6 about pixel centres, crop (16, 16) ->
# 160x96 augmented image; stereo features at stride 4 (24x40), depth grid at
# stride 8 (12x20).  Two cameras (B=1, N=2), each looking at its own
# fronto-parallel textured plane Z = depth (camera-T frame).
FX, FY, CX, CY = 260.0, 255.0, 159.5, 95.5
SCALE, CROP = 0.6, (16.0, 16.0)
IMG_HW = (96, 160)
STEREO_STRIDE, GRID_STRIDE = 4, 8
CHANNELS = 16
POSES = [  # cur2prev: X_prev = R X_cur + t
    (0.00, np.array([-2.0, 0.00, -0.3])),
    (0.02, np.array([1.6, 0.10, 0.5])),     # (yaw rad, t)
]
WAVES, WAVELENGTH_CELLS = 3, (4.0, 10.0)
TEMPERATURE = 0.05
HYPS0 = np.linspace(2.25, 57.75, 12)        # round-0 hypotheses, default bins


@pytest.fixture(autouse=True, scope='module')
def _one_thread(suite_threads):
    """Tiny tensors: more threads only spin on the shared cores (OpenMP
    barriers make small index_add_ calls 100x slower under load)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(suite_threads)
    yield
    torch.set_num_threads(threads)


def _rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _k():
    return np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1.0]])


def _unaug(uv):
    return (uv + np.array(CROP) + 0.5) / SCALE - 0.5


def _aug(uv):
    return SCALE * (uv + 0.5) - 0.5 - np.array(CROP)


def _cell_centers(stride):
    h, w = IMG_HW[0] // stride, IMG_HW[1] // stride
    v, u = np.meshgrid((np.arange(h) + 0.5) * stride - 0.5,
                       (np.arange(w) + 0.5) * stride - 0.5, indexing='ij')
    return np.stack([u, v], -1)                      # (h, w, 2) augmented


def _texture(xy, seed, depth):
    """C channels of unit power on the plane, each a sum of WAVES random
    sinusoids with wavelengths of WAVELENGTH_CELLS stereo cells at that
    depth (band-limited, so bilinear sampling keeps most of the contrast)."""
    rng = np.random.default_rng(seed)
    cell_m = STEREO_STRIDE / (FX * SCALE) * depth
    shape = (CHANNELS, WAVES)
    k = 2 * np.pi / (rng.uniform(*WAVELENGTH_CELLS, shape) * cell_m)
    ang = rng.uniform(0, np.pi, shape)
    phase = rng.uniform(0, 2 * np.pi, shape)
    arg = (xy[..., None, None, 0] * np.cos(ang)
           + xy[..., None, None, 1] * np.sin(ang)) * k + phase
    return math.sqrt(2 / WAVES) * np.sin(arg).sum(-1)  # (..., C)


def _render(depths, seed=0):
    """(feat_cur, feat_prev) (N, C, 24, 40) float32 of the textured planes."""
    kinv = np.linalg.inv(_k())
    uv = _unaug(_cell_centers(STEREO_STRIDE))
    rays = np.concatenate([uv, np.ones(uv.shape[:2] + (1,))], -1) @ kinv.T
    cur, prev = [], []
    for n, (depth, (yaw, t)) in enumerate(zip(depths, POSES)):
        r = _rot_y(yaw)
        pts = rays * depth                             # z = depth (T frame)
        cur.append(_texture(pts[..., :2], seed + n, depth))
        # T-1 ray lam * ray in the prev frame is X_cur = R^T (lam ray - t);
        # intersect with Z_cur = depth
        d_cur = rays @ r                                # R^T ray (row form)
        o_cur = -(r.T @ t)
        lam = (depth - o_cur[2]) / d_cur[..., 2]
        x = o_cur + lam[..., None] * d_cur
        prev.append(_texture(x[..., :2], seed + n, depth))
    as_t = lambda a: torch.tensor(np.stack(a), dtype=torch.float32).permute(
        0, 3, 1, 2).contiguous()
    return as_t(cur), as_t(prev)


def _geometry():
    k4 = np.eye(4)
    k4[:3, :3] = _k()
    aug = np.eye(4)
    aug[0, 0] = aug[1, 1] = SCALE
    aug[:2, 3] = 0.5 * (SCALE - 1) - np.array(CROP)
    poses = []
    for yaw, t in POSES:
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = _rot_y(yaw), t
        poses.append(m)
    f = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)
    n = len(POSES)
    geometry = dict(cam2img=f([[k4] * n, [k4] * n])[None],
                    img_aug=f([[aug] * n, [aug] * n])[None],
                    cur2prev_cam=f(poses)[None])
    return BatchCameraGeometry(geometry).stereo_pair()


def _visible_mask(depths, margin=1.0):
    """(N, 12, 20) depth-grid pixels whose true match lies inside the T-1
    stereo map (margin in stereo cells)."""
    kinv = np.linalg.inv(_k())
    uv = _unaug(_cell_centers(GRID_STRIDE))
    rays = np.concatenate([uv, np.ones(uv.shape[:2] + (1,))], -1) @ kinv.T
    masks = []
    for depth, (yaw, t) in zip(depths, POSES):
        p = (rays * depth) @ _rot_y(yaw).T + t
        q = p @ _k().T
        cells = (_aug(q[..., :2] / q[..., 2:]) + 0.5) / STEREO_STRIDE - 0.5
        hs, ws = IMG_HW[0] // STEREO_STRIDE, IMG_HW[1] // STEREO_STRIDE
        x, y = cells[..., 0], cells[..., 1]
        masks.append((x >= margin) & (x <= ws - 1 - margin)
                     & (y >= margin) & (y <= hs - 1 - margin))
    return np.stack(masks)


def _objects(mask):
    """ObjectPixels with one object per image holding the mask's pixels."""
    mask = torch.as_tensor(mask)
    n, h, w = mask.shape
    pix = mask.reshape(-1).nonzero().squeeze(1)
    img = pix // (h * w)
    num_obj = n
    return ObjectPixels(
        n, (h, w), GRID_STRIDE, pixel_index=pix, object_id=img,
        image_index=torch.arange(num_obj), label=torch.zeros(num_obj).long(),
        group=torch.zeros(num_obj).long(),
        box_hw=torch.full((num_obj, 2), 0.5), box=torch.zeros(num_obj, 4),
        score=torch.ones(num_obj), gt_index=torch.full((num_obj,), -1))


def _correlation_sbl(**kw):
    cfg = dict(in_channels=CHANNELS, cost='correlation', score='correlation',
               temperature=TEMPERATURE, normalize=True)
    cfg.update(kw)
    return SelfBoostingStereo(**cfg)


def _true_depth(objects, depths):
    return torch.tensor(depths, dtype=torch.float32)[objects.pixel_image()]


# ------------------------------------------------------------ correctness --
def test_round0_correlation_finds_plane_depth():
    # planes within 0.15 m of a round-0 hypothesis: with 5 m between the 12
    # hypotheses round 0 resolves a depth to one bin only near one of them
    depths = [HYPS0[2] - 0.14, HYPS0[1] + 0.1]
    feat_cur, feat_prev = _render(depths)
    objects = _objects(_visible_mask(depths))
    assert objects.num_pixels > 200
    out = _correlation_sbl(rounds=1, num_hypotheses=(12,))(
        feat_cur, feat_prev, objects=objects, **_geometry())
    mu = out['record'][0]['mu']
    err = (mu - _true_depth(objects, depths)).abs()
    assert float((err <= 0.5).float().mean()) >= 0.9      # one bin = 0.5 m
    assert float(out['record'][0]['sigma'].median()) < 0.5
    # the interpolated distribution peaks at the bin of the true depth
    centers = torch.arange(112) * 0.5 + 2.25
    peak = centers[out['stereo_prob'].argmax(1)]
    assert float(((peak - _true_depth(objects, depths)).abs() <= 0.5)
                 .float().mean()) >= 0.9


def test_dense_hypotheses_find_arbitrary_depth():
    # one round with the 112 bin centres as hypotheses: any depth
    depths = [13.9, 9.3]
    feat_cur, feat_prev = _render(depths, seed=3)
    objects = _objects(_visible_mask(depths))
    out = _correlation_sbl(rounds=1, num_hypotheses=(112,))(
        feat_cur, feat_prev, objects=objects, **_geometry())
    err = (out['mu'] - _true_depth(objects, depths)).abs()
    assert float((err <= 0.5).float().mean()) >= 0.9


def test_round1_reduces_sigma():
    # planes half-way between round-0 hypotheses: round 0 is uncertain for
    # about half of the pixels, which round 1 boosts
    depths = [0.5 * (HYPS0[2] + HYPS0[3]), 0.5 * (HYPS0[1] + HYPS0[2])]
    feat_cur, feat_prev = _render(depths, seed=5)
    objects = _objects(_visible_mask(depths))
    out = _correlation_sbl(rounds=2, num_hypotheses=(12, 20),
                           sigma_thr=1.0)(
        feat_cur, feat_prev, objects=objects, **_geometry())
    r0, r1 = out['record']
    kept = r0['kept']
    assert float(kept.float().mean()) > 0.3
    assert torch.equal(r1['object_pixel'], r0['object_pixel'][kept])
    sigma0 = r0['sigma'][kept]
    assert float((r1['sigma'] < sigma0).float().mean()) >= 0.9
    assert float(r1['sigma'].median()) < 0.6 * float(sigma0.median())
    true = _true_depth(objects, depths)[kept]
    err0 = (r0['mu'][kept] - true).abs()
    err1 = (r1['mu'] - true).abs()
    assert float(err1.median()) < 0.25 * float(err0.median())
    assert float((err1 <= 0.5).float().mean()) >= 0.8
    # round-1 hypotheses: 20 uniform in [mu0 - 3 sigma0, mu0 + 3 sigma0],
    # clipped to the range of the bin centres
    mu0 = r0['mu'][kept]
    lo = (mu0 - 3 * sigma0).clamp(2.25, 57.75)
    hi = (mu0 + 3 * sigma0).clamp(2.25, 57.75)
    expect = lo[:, None] + (hi - lo)[:, None] * torch.linspace(0, 1, 20)
    torch.testing.assert_close(r1['hypotheses'], expect)


def test_filtering_keeps_uncertain_pixels_only():
    # camera 0 near a hypothesis (confident), camera 1 half-way (uncertain)
    depths = [HYPS0[2] - 0.1, 0.5 * (HYPS0[1] + HYPS0[2])]
    feat_cur, feat_prev = _render(depths, seed=7)
    objects = _objects(_visible_mask(depths))
    thr = 1.0
    out = _correlation_sbl(rounds=2, sigma_thr=thr)(
        feat_cur, feat_prev, objects=objects, **_geometry())
    r0, r1 = out['record']
    assert torch.equal(r0['filtered'], r0['sigma'] < thr)
    assert torch.equal(r0['kept'], ~r0['filtered'])
    assert torch.equal(r1['object_pixel'], r0['object_pixel'][r0['kept']])
    assert torch.equal(r1['pixel_index'],
                       objects.pixel_index[r1['object_pixel']])
    expected_round = r0['kept'].long()
    assert torch.equal(out['final_round'], expected_round)
    cam = objects.pixel_image()
    kept0 = float(r0['kept'][cam == 0].float().mean())
    kept1 = float(r0['kept'][cam == 1].float().mean())
    assert kept0 < 0.1 and kept1 > kept0 + 0.2
    # every pixel has a distribution over the 112 bins
    torch.testing.assert_close(out['stereo_prob'].sum(1),
                               torch.ones(objects.num_pixels))
    torch.testing.assert_close(out['stereo_logits'],
                               torch.log(out['stereo_prob'] + 1e-4))


def test_hypotheses_to_bins_is_linear_interpolation():
    g = torch.Generator().manual_seed(0)
    prob = torch.rand(6, 20, generator=g, dtype=torch.float64)
    prob /= prob.sum(1, keepdim=True)
    lo = torch.tensor([2.25, 10.0, 30.3, 56.0, 2.25, 20.1],
                      dtype=torch.float64)
    hi = torch.tensor([57.75, 17.3, 31.0, 57.75, 3.0, 20.9],
                      dtype=torch.float64)
    centers = torch.arange(112, dtype=torch.float64) * 0.5 + 2.25
    out = hypotheses_to_bins(prob, lo, hi, centers)
    for p in range(6):
        hyps = np.linspace(float(lo[p]), float(hi[p]), 20)
        ref = np.interp(centers.numpy(), hyps, prob[p].numpy(), left=0,
                        right=0)
        np.testing.assert_allclose(out[p].numpy(), ref / ref.sum(),
                                   rtol=1e-9, atol=1e-12)


def test_cost_volumes_against_numpy():
    rng = np.random.default_rng(0)
    f_cur = rng.standard_normal((3, 8))
    f_prev = rng.standard_normal((3, 5, 8))
    sbl = SelfBoostingStereo(in_channels=8, num_groups=2)
    got = sbl._cost_volume(torch.tensor(f_cur), torch.tensor(f_prev))
    ref = np.stack([(f_cur[:, None, g * 4:(g + 1) * 4]
                     * f_prev[..., g * 4:(g + 1) * 4]).mean(-1)
                    for g in range(2)], -1)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-12)
    # normalised: the mean over groups is the cosine similarity
    sbl = SelfBoostingStereo(in_channels=8, num_groups=2, normalize=True)
    got = sbl._cost_volume(torch.tensor(f_cur), torch.tensor(f_prev))
    cos = (f_cur[:, None] * f_prev).sum(-1) / (
        np.linalg.norm(f_cur, axis=-1)[:, None]
        * np.linalg.norm(f_prev, axis=-1))
    np.testing.assert_allclose(got.mean(-1).numpy(), cos, rtol=1e-10)
    # concat: the MLP sees [f_T, f_T-1]
    sbl = SelfBoostingStereo(in_channels=8, cost='concat').double()
    got = sbl._cost_volume(torch.tensor(f_cur), torch.tensor(f_prev))
    pair = torch.cat([torch.tensor(f_cur)[:, None].expand(3, 5, 8),
                      torch.tensor(f_prev)], -1)
    torch.testing.assert_close(got, sbl.cost_mlp(pair))


def test_dense_helpers():
    objects = _objects(np.random.default_rng(0).random((2, 12, 20)) < 0.3)
    vals = torch.randn(objects.num_pixels, 5)
    dense = scatter_object_pixels(vals, objects)
    ref = torch.zeros(2, 5, 12, 20)
    for p, idx in enumerate(objects.pixel_index.tolist()):
        i, rem = divmod(idx, 240)
        ref[i, :, rem // 20, rem % 20] = vals[p]
    torch.testing.assert_close(dense, ref)
    mono = torch.randn(2, 5, 12, 20)
    torch.testing.assert_close(add_stereo_logits(mono, vals, objects),
                               mono + ref)
    with pytest.raises(ValueError, match='mono_logits'):
        add_stereo_logits(mono[:, :4], vals, objects)


# -------------------------------------------------------------- gradients --
def _random_inputs(mask_density=0.4, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    feat_cur = torch.randn(2, CHANNELS, 24, 40, generator=g, dtype=dtype)
    feat_prev = torch.randn(2, CHANNELS, 24, 40, generator=g, dtype=dtype)
    mask = torch.rand(2, 12, 20, generator=g) < mask_density
    geometry = {k: v.to(dtype) for k, v in _geometry().items()}
    return feat_cur, feat_prev, _objects(mask), geometry


@pytest.mark.parametrize('cost', ['group_correlation', 'concat'])
def test_gradients_reach_features_and_weights(cost):
    feat_cur, feat_prev, objects, geo = _random_inputs()
    feat_cur.requires_grad_()
    feat_prev.requires_grad_()
    sbl = SelfBoostingStereo(in_channels=CHANNELS, cost=cost, num_groups=4,
                             sigma_thr=0.0)
    with torch.no_grad():
        sigma0 = sbl(feat_cur, feat_prev, objects=objects,
                     **geo)['record'][0]['sigma']
    sbl.sigma_thr = float(sigma0.median())     # boost about half the pixels
    out = sbl(feat_cur, feat_prev, objects=objects, **geo)
    assert out['stereo_logits'].shape == (objects.num_pixels, 112)
    assert len(out['record']) == 2 and 0 < len(out['record'][1]['mu']) < \
        objects.num_pixels
    w = torch.randn(out['stereo_logits'].shape)
    (out['stereo_logits'] * w).sum().backward()
    for name, t in [('feat_cur', feat_cur), ('feat_prev', feat_prev)] + list(
            sbl.named_parameters()):
        assert t.grad is not None and torch.isfinite(t.grad).all(), name
        assert float(t.grad.abs().sum()) > 0, name
    # detach_prev stops the T-1 gradient only
    feat_prev.grad = None
    sbl.detach_prev = True
    sbl(feat_cur, feat_prev, objects=objects, **geo)['stereo_logits'].sum(
    ).backward()
    assert feat_prev.grad is None and feat_cur.grad is not None


def test_gradcheck_one_round_float64():
    # one round: the hypotheses are fixed, so the whole forward is smooth in
    # the features (later rounds place hypotheses from no-grad mu / sigma)
    g = torch.Generator().manual_seed(2)
    shape = (1, 2, 4, 6)                 # stride-4 features of a 16x24 image
    feat_cur = torch.randn(shape, generator=g, dtype=torch.float64,
                           requires_grad=True)
    feat_prev = torch.randn(shape, generator=g, dtype=torch.float64,
                            requires_grad=True)
    pix = torch.tensor([1, 2, 4, 5])     # 2x3 depth grid at stride 8
    objects = ObjectPixels(
        1, (2, 3), 8, pixel_index=pix, object_id=torch.zeros_like(pix),
        image_index=torch.zeros(1).long(), label=torch.zeros(1).long(),
        group=torch.zeros(1).long(), box_hw=torch.ones(1, 2),
        box=torch.zeros(1, 4), score=torch.ones(1),
        gt_index=torch.full((1,), -1))
    # the scene's cameras with the augmented image scaled to 24x16 pixels
    geo = {k: v[:, :1].double() for k, v in _geometry().items()}
    for key in ('img_aug_cur', 'img_aug_prev'):
        geo[key] = geo[key].clone()
        geo[key][..., :2, :] *= 0.15
    sbl = SelfBoostingStereo(in_channels=2, num_groups=2, rounds=1,
                             num_hypotheses=(4,), conv_channels=(2,),
                             norm_cfg=None).double()
    fn = lambda a, b: sbl(a, b, objects=objects, **geo)['stereo_logits']
    assert torch.autograd.gradcheck(fn, (feat_cur, feat_prev), atol=1e-5,
                                    fast_mode=True)


def test_zero_object_pixels():
    feat_cur, feat_prev, _, geo = _random_inputs()
    feat_cur.requires_grad_()
    feat_prev.requires_grad_()
    objects = ObjectPixels.empty(2, (12, 20), GRID_STRIDE)
    sbl = SelfBoostingStereo(in_channels=CHANNELS)
    out = sbl(feat_cur, feat_prev, objects=objects, **geo)
    assert out['stereo_logits'].shape == (0, 112)
    assert out['stereo_prob'].shape == (0, 112) and out['record'] == []
    out['stereo_logits'].sum().backward()
    assert torch.equal(feat_cur.grad, torch.zeros_like(feat_cur))
    for name, p in sbl.named_parameters():
        assert p.grad is not None and torch.equal(
            p.grad, torch.zeros_like(p)), name


def test_rounds_zero_is_off():
    feat_cur, feat_prev, objects, geo = _random_inputs()
    sbl = SelfBoostingStereo(in_channels=CHANNELS, rounds=0)
    assert len(list(sbl.parameters())) == 0
    out = sbl(feat_cur, feat_prev, objects=objects, **geo)
    assert torch.equal(out['stereo_logits'],
                       torch.zeros(objects.num_pixels, 112))
    assert out['record'] == []


@pytest.mark.parametrize('sigma_thr', [0.0])
def test_sparse_equals_dense_cost_volume_when_all_pixels_active(sigma_thr):
    feat_cur, feat_prev, _, geo = _random_inputs(seed=4)
    objects = _objects(torch.ones(2, 12, 20, dtype=torch.bool))
    sparse = SelfBoostingStereo(in_channels=CHANNELS, sigma_thr=sigma_thr)
    dense = SelfBoostingStereo(in_channels=CHANNELS, sigma_thr=sigma_thr,
                               backend='dense')
    dense.load_state_dict(sparse.state_dict())
    a = sparse(feat_cur, feat_prev, objects=objects, **geo)
    b = dense(feat_cur, feat_prev, objects=objects, **geo)
    torch.testing.assert_close(b['stereo_logits'], a['stereo_logits'],
                               rtol=0, atol=1e-4)
    torch.testing.assert_close(b['record'][1]['hypotheses'],
                               a['record'][1]['hypotheses'])


@pytest.mark.skipif(not spconv_available(),
                    reason='optional spconv 2.x not installed (pip install '
                           'spconv)')
def test_spconv_backend_forward_matches_torch():
    feat_cur, feat_prev, objects, geo = _random_inputs(seed=6)
    ours = SelfBoostingStereo(in_channels=CHANNELS).eval()
    theirs = SelfBoostingStereo(in_channels=CHANNELS, backend='spconv').eval()
    theirs.load_state_dict(ours.state_dict())
    with torch.no_grad():
        a = ours(feat_cur, feat_prev, objects=objects, **geo)
        b = theirs(feat_cur, feat_prev, objects=objects, **geo)
    torch.testing.assert_close(b['stereo_logits'], a['stereo_logits'],
                               rtol=0, atol=1e-4)


# ----------------------------------------------------------------- config --
def test_registry_and_bad_input():
    sbl = MODELS.build(dict(type='iabev.SelfBoostingStereo', in_channels=CHANNELS))
    assert isinstance(sbl, SelfBoostingStereo)
    assert sbl.num_hypotheses[:2] == (12, 20) and sbl.rounds == 2
    for bad in (dict(rounds=4), dict(cost='l1'), dict(score='mlp'),
                dict(score='correlation', cost='concat'),
                dict(num_groups=5), dict(backend='cuda'),
                dict(rounds=3, num_hypotheses=(12, 20))):
        with pytest.raises(ValueError):
            SelfBoostingStereo(in_channels=CHANNELS, **bad)
    feat_cur, feat_prev, objects, geo = _random_inputs()
    with pytest.raises(ValueError, match='feat_cur'):
        sbl(feat_cur[:, :8], feat_prev, objects=objects, **geo)
    with pytest.raises(ValueError, match='feat_prev'):
        sbl(feat_cur, feat_prev[:, :, :12], objects=objects, **geo)
    geo_bad = dict(geo, cur2prev_cam=geo['cur2prev_cam'][:, :1])
    with pytest.raises(ValueError, match='cur2prev_cam'):
        sbl(feat_cur, feat_prev, objects=objects, **geo_bad)
    eye = torch.eye(4).expand(1, 2, 2, 4, 4)
    with pytest.raises(KeyError, match='cur2prev_cam'):
        BatchCameraGeometry(dict(cam2img=eye, img_aug=eye)).stereo_pair()


def test_sigma_threshold_in_hypothesis_steps():
    """``sigma_unit='step'``: settled where sigma < sigma_thr x the round's
    hypothesis spacing (round 0: (last - first bin centre) / (L0 - 1))."""
    depths = [HYPS0[2] - 0.1, 0.5 * (HYPS0[1] + HYPS0[2])]
    feat_cur, feat_prev = _render(depths, seed=7)
    objects = _objects(_visible_mask(depths))
    out = {}
    for unit in ('metre', 'step'):
        out[unit] = _correlation_sbl(rounds=2, sigma_thr=1.0, sigma_unit=unit)(
            feat_cur, feat_prev, objects=objects, **_geometry())
    r0m, r0s = out['metre']['record'][0], out['step']['record'][0]
    torch.testing.assert_close(r0s['sigma'], r0m['sigma'])
    spacing = r0s['hypotheses'][:, 1] - r0s['hypotheses'][:, 0]
    assert torch.equal(r0s['filtered'], r0s['sigma'] < spacing)
    assert float(spacing.min()) > 4.0          # ~5 m steps in round 0
    # the step unit settles strictly more pixels here
    assert int(r0s['filtered'].sum()) > int(r0m['filtered'].sum())
    with pytest.raises(ValueError, match='sigma_unit'):
        SelfBoostingStereo(in_channels=8, sigma_unit='bins')


def test_fusion_readings():
    from iabev_plugin.models.depth.self_boosting_stereo import fuse_stereo
    g = torch.Generator().manual_seed(0)
    mask = torch.rand(2, 12, 20, generator=g) < 0.3
    objects = _objects(mask)
    d = 14
    mono = torch.randn(2, d, 12, 20, generator=g)
    prob = torch.rand(objects.num_pixels, d, generator=g)
    prob = prob / prob.sum(1, keepdim=True)
    stereo = dict(stereo_prob=prob, stereo_logits=torch.log(prob + 1e-4))
    cell = objects.pixel_index % (12 * 20)
    img = objects.pixel_image()
    bg = ~mask.view(2, 1, 12, 20).expand(2, d, 12, 20)
    mono_p = mono.flatten(2)[img, :, cell]
    expected = dict(
        product=(mono_p + torch.log(prob + 1e-4)).softmax(1),
        prob_sum=0.5 * (mono_p.softmax(1) + prob),
        logit_sum=(mono_p + prob).softmax(1))
    for fusion, want in expected.items():
        fused = fuse_stereo(mono, stereo, objects, fusion)
        assert torch.equal(fused[bg], mono[bg])          # background: mono
        got = fused.flatten(2)[img, :, cell].softmax(1)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match='fusion'):
        fuse_stereo(mono, stereo, objects, 'max')


# ------------------------------------------------ cost sampling per cell --
def _sample_map(feat, u, v, img_hw):
    """Bilinear sample (C,) of one (C, H_s, W_s) map at augmented pixel
    (u, v) with F.grid_sample (cell j centred at pixel (j + 0.5) s - 0.5)."""
    grid = torch.stack([2 * (u + 0.5) / img_hw[1] - 1,
                        2 * (v + 0.5) / img_hw[0] - 1]).view(1, 1, 1, 2)
    return torch.nn.functional.grid_sample(
        feat[None], grid.to(feat.dtype), mode='bilinear',
        padding_mode='zeros', align_corners=False).view(-1)


def _brute_force_cost(feat_cur, feat_prev, objects, geo, hyps, groups,
                      sampling):
    """(P, L, G) group-correlation cost by a loop over object pixels, sample
    positions and hypotheses, each projected through explicit 3D points:
    original pixel = inv(img_aug_T) (u, v, d, 1); X_T = inv(cam2img_T)
    (u d, v d, d, 1); X_T-1 = cur2prev X_T; (x z, y z, z) = cam2img_T-1
    X_T-1; augmented pixel = img_aug_T-1 (x, y, z, 1)."""
    img_hw = objects.img_hw
    stride_s = img_hw[0] / feat_cur.shape[2]
    s = objects.stride
    k = int(round(s / stride_s))
    h, w = objects.feat_hw
    m = {key: val.reshape(-1, 4, 4).double() for key, val in geo.items()}
    c = feat_cur.shape[1]
    rows = []
    for p, flat in enumerate(objects.pixel_index.tolist()):
        i, rem = divmod(flat, h * w)
        row, col = divmod(rem, w)
        if sampling == 'centre':
            pix = [((col + 0.5) * s - 0.5, (row + 0.5) * s - 0.5)]
        else:
            pix = [(col * s + (kx + 0.5) * stride_s - 0.5,
                    row * s + (ky + 0.5) * stride_s - 0.5)
                   for ky in range(k) for kx in range(k)]
        per_pos = []
        for u, v in pix:
            u, v = (torch.tensor(float(a), dtype=torch.float64) for a in (u, v))
            f_c = _sample_map(feat_cur[i], u, v, img_hw)
            per_l = []
            for d in hyps[p].tolist():
                d = torch.tensor(d, dtype=torch.float64)
                one = torch.ones((), dtype=torch.float64)
                orig = torch.linalg.inv(m['img_aug_cur'][i]) @ torch.stack(
                    [u, v, d, one])
                x_cur = torch.linalg.inv(m['cam2img_cur'][i]) @ torch.stack(
                    [orig[0] * d, orig[1] * d, orig[2], orig[3]])
                q = m['cam2img_prev'][i] @ (m['cur2prev_cam'][i] @ x_cur)
                z = q[2]
                if z <= 1e-3:
                    f_p = torch.zeros(c, dtype=feat_prev.dtype)
                else:
                    aug = m['img_aug_prev'][i] @ torch.stack(
                        [q[0] / z, q[1] / z, z, one])
                    f_p = _sample_map(feat_prev[i], aug[0], aug[1], img_hw)
                per_l.append((f_c * f_p).view(groups, c // groups).mean(-1))
            per_pos.append(torch.stack(per_l))               # (L, G)
        rows.append(torch.stack(per_pos).mean(0))
    return torch.stack(rows)                                 # (P, L, G)


@pytest.mark.parametrize('sampling', ['centre', 'cell_mean'])
def test_cost_sampling_against_a_per_pixel_loop(sampling):
    """One round, correlation scores: the module's stereo distribution,
    mu and the gradients into both frames' features equal the ones of a
    brute-force cost (per pixel, per stride-4 position of the stride-8 cell,
    per hypothesis, through explicit 3D points)."""
    feat_cur, feat_prev, objects, geo = _random_inputs(
        mask_density=0.05, seed=3, dtype=torch.float64)
    assert 0 < objects.num_pixels < 40
    num_l, groups, temp = 6, 4, 0.5
    sbl = SelfBoostingStereo(in_channels=CHANNELS, num_groups=groups,
                             rounds=1, num_hypotheses=(num_l,),
                             score='correlation', temperature=temp,
                             cost_sampling=sampling).double()
    a = feat_cur.clone().requires_grad_()
    b = feat_prev.clone().requires_grad_()
    out = sbl(a, b, objects=objects, **geo)
    weights = torch.randn(out['stereo_prob'].shape, dtype=torch.float64,
                          generator=torch.Generator().manual_seed(1))
    (out['stereo_prob'] * weights).sum().backward()

    ra = feat_cur.clone().requires_grad_()
    rb = feat_prev.clone().requires_grad_()
    lo, hi = sbl.depth_min, sbl.depth_max
    hyps = torch.linspace(lo, hi, num_l, dtype=torch.float64).expand(
        objects.num_pixels, num_l)
    cost = _brute_force_cost(ra, rb, objects, geo, hyps, groups, sampling)
    prob = (cost.mean(-1) / temp).softmax(1)
    ref = hypotheses_to_bins(prob, torch.full((objects.num_pixels,), lo,
                                              dtype=torch.float64),
                             torch.full((objects.num_pixels,), hi,
                                        dtype=torch.float64),
                             sbl.bin_centers.double())
    (ref * weights).sum().backward()
    torch.testing.assert_close(out['stereo_prob'], ref, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(out['mu'], (prob * hyps).sum(1), rtol=1e-9,
                               atol=1e-9)
    torch.testing.assert_close(a.grad, ra.grad, rtol=1e-8, atol=1e-12)
    torch.testing.assert_close(b.grad, rb.grad, rtol=1e-8, atol=1e-12)
    assert float(a.grad.abs().sum()) > 0 and float(b.grad.abs().sum()) > 0
    if sampling == 'cell_mean':
        # the readings differ: averaging over the cell is not the centre
        centre = SelfBoostingStereo(in_channels=CHANNELS, num_groups=groups,
                                    rounds=1, num_hypotheses=(num_l,),
                                    score='correlation',
                                    temperature=temp).double()
        other = centre(feat_cur, feat_prev, objects=objects, **geo)
        gap = (other['stereo_prob'] - out['stereo_prob']).detach().abs().max()
        assert float(gap) > 1e-3


def test_cell_mean_runs_with_the_conv_matcher_and_checks_strides():
    feat_cur, feat_prev, objects, geo = _random_inputs(mask_density=0.2)
    feat_cur.requires_grad_()
    sbl = SelfBoostingStereo(in_channels=CHANNELS, num_groups=4,
                             cost_sampling='cell_mean')
    out = sbl(feat_cur, feat_prev, objects=objects, **geo)
    assert out['stereo_logits'].shape == (objects.num_pixels, 112)
    out['stereo_logits'].sum().backward()
    assert all(p.grad is not None for p in sbl.parameters())
    with pytest.raises(ValueError, match='cost_sampling'):
        SelfBoostingStereo(in_channels=CHANNELS, cost_sampling='mean')
    # stereo features coarser than the depth grid: no cells to average
    coarse = torch.randn(2, CHANNELS, 6, 10)
    with pytest.raises(ValueError, match='multiple of the stereo feature'):
        sbl(coarse, coarse, objects=objects, **geo)


# ------------------------------------------- matcher levers (issue 20) --
from iabev_plugin.models.depth.self_boosting_stereo import (  # noqa: E402
    fuse_stereo, hypotheses_to_bins_at, round0_hypotheses, stereo_baseline)
from iabev_plugin.models.losses.stereo_matching_loss import (  # noqa: E402
    StereoMatchingLoss, stereo_matching_loss, two_hot_targets)


def test_inverse_depth_hypotheses_have_equal_inverse_steps():
    h = round0_hypotheses(32, 2.25, 57.75, 'inverse', dtype=torch.float64)
    assert float(h[0]) == 2.25 and float(h[-1]) == 57.75
    inv_steps = torch.diff(1.0 / h)
    torch.testing.assert_close(inv_steps, inv_steps.mean().expand(31),
                               rtol=1e-9, atol=1e-12)
    assert bool((torch.diff(h) > 0).all())
    # near steps are short, far ones long: 1/2.25 - 1/57.75 over 31 steps
    step = (1 / 2.25 - 1 / 57.75) / 31
    assert math.isclose(float(h[1]), 1 / (1 / 2.25 - step), rel_tol=1e-12)
    u = round0_hypotheses(12, 2.25, 57.75, 'uniform', dtype=torch.float64)
    torch.testing.assert_close(u, torch.tensor(HYPS0))
    with pytest.raises(ValueError, match='spacing'):
        round0_hypotheses(4, 2.0, 5.0, 'log')


def test_hypotheses_to_bins_at_any_spacing_against_numpy():
    g = torch.Generator().manual_seed(3)
    centers = torch.arange(112, dtype=torch.float64) * 0.5 + 2.25
    # uniform hypotheses: the same as the uniform interpolation
    prob = torch.rand(5, 12, generator=g, dtype=torch.float64)
    lo = torch.tensor([2.25, 5.0, 10.0, 2.25, 30.0], dtype=torch.float64)
    hi = lo + torch.tensor([55.5, 3.0, 7.3, 1.0, 20.0], dtype=torch.float64)
    hyps = lo[:, None] + (hi - lo)[:, None] * torch.linspace(
        0, 1, 12, dtype=torch.float64)
    torch.testing.assert_close(hypotheses_to_bins_at(prob, hyps, centers),
                               hypotheses_to_bins(prob, lo, hi, centers))
    # inverse-depth hypotheses against np.interp (zero outside the range)
    hyps = round0_hypotheses(32, 2.25, 57.75, 'inverse',
                             dtype=torch.float64)[None].expand(5, 32)
    prob = torch.rand(5, 32, generator=g, dtype=torch.float64)
    got = hypotheses_to_bins_at(prob, hyps, centers)
    for p in range(5):
        ref = np.interp(centers.numpy(), hyps[p].numpy(), prob[p].numpy())
        ref = ref / ref.sum()
        np.testing.assert_allclose(got[p].numpy(), ref, rtol=1e-10)


def _geometry_with_static_camera0():
    geo = _geometry()
    m = geo['cur2prev_cam'].clone()
    m[0, 0] = torch.eye(4)             # camera 0: T-1 is T (first frame)
    return dict(geo, cur2prev_cam=m)


def test_zero_baseline_images_get_no_stereo_and_keep_mono():
    depths = [9.0, 14.0]
    feat_cur, feat_prev = _render(depths)
    objects = _objects(_visible_mask(depths))
    geo = _geometry_with_static_camera0()
    base = stereo_baseline(geo['cur2prev_cam'])
    torch.testing.assert_close(base, torch.tensor(
        [0.0, float(np.linalg.norm(POSES[1][1]))]))
    sbl = _correlation_sbl(min_baseline=0.5)
    out = sbl(feat_cur, feat_prev, objects=objects, **geo)
    cam = objects.pixel_image()
    assert torch.equal(out['stereo_valid'], cam == 1)
    assert torch.equal(out['record'][0]['object_pixel'],
                       (cam == 1).nonzero().squeeze(1))
    assert bool((out['final_round'][cam == 0] == -1).all())
    assert float(out['stereo_logits'][cam == 0].abs().max()) == 0.0
    assert float(out['stereo_prob'][cam == 0].abs().max()) == 0.0
    # camera 1 gets what it gets without the switch (correlation scores have
    # no batch statistics)
    ref = _correlation_sbl()(feat_cur, feat_prev, objects=objects, **geo)
    torch.testing.assert_close(out['stereo_logits'][cam == 1],
                               ref['stereo_logits'][cam == 1])
    # every fusion keeps the mono logits of the zero-baseline pixels
    g = torch.Generator().manual_seed(0)
    mono = torch.randn(2, 112, 12, 20, generator=g)
    for fusion in ('product', 'prob_sum', 'logit_sum'):
        fused = fuse_stereo(mono, out, objects, fusion)
        keep = fused.softmax(1)[0]
        torch.testing.assert_close(keep, mono.softmax(1)[0])
        assert not torch.allclose(fused.softmax(1)[1], mono.softmax(1)[1])
    # off by default: the static camera runs stereo as before
    assert bool(ref['stereo_valid'].all())


def test_exclude_mask_drops_exactly_those_pixels():
    feat_cur, feat_prev, objects, geo = _random_inputs()
    g = torch.Generator().manual_seed(1)
    exclude = torch.rand(objects.num_pixels, generator=g) < 0.3
    sbl = _correlation_sbl(rounds=2, sigma_thr=0.0)
    out = sbl(feat_cur, feat_prev, objects=objects, exclude=exclude, **geo)
    assert torch.equal(out['stereo_valid'], ~exclude)
    assert torch.equal(out['record'][0]['object_pixel'],
                       (~exclude).nonzero().squeeze(1))
    assert float(out['stereo_logits'][exclude].abs().max()) == 0.0
    ref = sbl(feat_cur, feat_prev, objects=objects, **geo)
    torch.testing.assert_close(out['stereo_logits'][~exclude],
                               ref['stereo_logits'][~exclude])
    with pytest.raises(ValueError, match='exclude'):
        sbl(feat_cur, feat_prev, objects=objects, exclude=exclude[:-1], **geo)
    # everything excluded: zero logits, still connected for backward
    feat_cur.requires_grad_()
    none = sbl(feat_cur, feat_prev, objects=objects,
               exclude=torch.ones_like(exclude), **geo)
    assert none['record'] == [] and not bool(none['stereo_valid'].any())
    none['stereo_logits'].sum().backward()
    assert feat_cur.grad is not None and float(feat_cur.grad.abs().sum()) == 0


def test_inverse_spacing_resolves_a_near_plane_uniform_does_not():
    # a near plane half-way between uniform hypotheses 2.25 and 7.3 m: the
    # uniform round 0 cannot place it, 32 inverse-depth hypotheses can
    depths = [4.6, 5.2]
    feat_cur, feat_prev = _render(depths, seed=11)
    objects = _objects(_visible_mask(depths))
    true = _true_depth(objects, depths)
    errs = {}
    for spacing, num in (('uniform', 12), ('inverse', 32)):
        out = _correlation_sbl(rounds=1, num_hypotheses=(num,),
                               hypothesis_spacing=spacing)(
            feat_cur, feat_prev, objects=objects, **_geometry())
        errs[spacing] = float(((out['mu'] - true).abs() / true).median())
        torch.testing.assert_close(out['stereo_prob'].sum(1),
                                   torch.ones(objects.num_pixels))
    assert errs['inverse'] < 0.05 < errs['uniform']


def test_two_hot_targets_and_matching_loss_by_hand():
    hyps = torch.tensor([[2.0, 4.0, 6.0], [2.0, 4.0, 6.0], [1.0, 3.0, 9.0]])
    depth = torch.tensor([5.0, 7.0, 4.5])
    target, inside = two_hot_targets(depth, hyps)
    assert inside.tolist() == [True, False, True]
    torch.testing.assert_close(target, torch.tensor(
        [[0.0, 0.5, 0.5], [0.0, 0.0, 0.0], [0.0, 0.75, 0.25]]))
    torch.testing.assert_close((target * hyps).sum(1)[inside], depth[inside])
    logits = torch.tensor([[0.0, 1.0, 2.0], [1.0, 0.0, 0.0],
                           [0.5, -1.0, 0.0]], requires_grad=True)
    lp = logits.log_softmax(1)
    record = [dict(object_pixel=torch.tensor([0, 1, 2]), hypotheses=hyps,
                   log_prob=lp)]
    valid = torch.tensor([True, True, True])
    loss = stereo_matching_loss(record, depth, valid)
    lpd = lp.detach()
    want = (-(0.5 * lpd[0, 1] + 0.5 * lpd[0, 2])
            - (0.75 * lpd[2, 1] + 0.25 * lpd[2, 2])) / 2
    torch.testing.assert_close(loss, want)
    loss.backward()
    # d CE / d logits = softmax - target on supervised rows, 0 elsewhere
    grad = (lpd.exp() - target) / 2
    grad[1] = 0
    torch.testing.assert_close(logits.grad, grad)
    # a second round adds its own mean; an invalid pixel gives no term
    record2 = record + [dict(object_pixel=torch.tensor([0]),
                             hypotheses=torch.tensor([[4.0, 5.0, 6.0]]),
                             log_prob=lpd[:1])]
    loss2 = stereo_matching_loss(record2, depth, valid)
    torch.testing.assert_close(loss2, want - lpd[0, 1])
    loss3 = stereo_matching_loss(record2, depth,
                                 torch.tensor([False, True, True]))
    torch.testing.assert_close(loss3, -(0.75 * lpd[2, 1] + 0.25 * lpd[2, 2]))


def test_matching_loss_gradient_reaches_the_matcher_and_features():
    feat_cur, feat_prev, objects, geo = _random_inputs()
    feat_cur.requires_grad_()
    feat_prev.requires_grad_()
    sbl = SelfBoostingStereo(in_channels=CHANNELS, num_groups=4,
                             sigma_thr=0.0, hypothesis_spacing='inverse',
                             num_hypotheses=(16, 8))
    out = sbl(feat_cur, feat_prev, objects=objects, **geo)
    depth = torch.full((objects.num_pixels,), 11.3)
    loss = stereo_matching_loss(out['record'], depth,
                                torch.ones(objects.num_pixels,
                                           dtype=torch.bool))
    assert float(loss) > 0
    loss.backward()
    for name, t in [('feat_cur', feat_cur), ('feat_prev', feat_prev)] + \
            list(sbl.matcher.named_parameters()):
        assert t.grad is not None and float(t.grad.abs().sum()) > 0, name


def test_matcher_learns_to_match_a_textured_plane():
    """The learned (conv) matcher, trained only by the matching loss on two
    textured planes seen from two known poses (a closed-form warp), learns
    to match: its median sigma and mu error fall on held-out planes at
    other depths."""
    torch.manual_seed(0)
    sbl = SelfBoostingStereo(in_channels=CHANNELS, num_groups=8,
                             normalize=True, rounds=1, num_hypotheses=(24,),
                             hypothesis_spacing='inverse', sigma_thr=0.0,
                             conv_channels=(8, 8))
    loss_fn_geo = _geometry()

    def batch(depths, seed):
        feat_cur, feat_prev = _render(depths, seed=seed)
        objects = _objects(_visible_mask(depths))
        return feat_cur, feat_prev, objects, _true_depth(objects, depths)

    train = [batch([6.0 + 2.5 * i, 21.0 - 2.0 * i], seed=20 + i)
             for i in range(4)]
    test = batch([8.7, 15.4], seed=40)

    def evaluate():
        sbl.eval()
        with torch.no_grad():
            fc, fp, obj, true = test
            out = sbl(fc, fp, objects=obj, **loss_fn_geo)
        sbl.train()
        return (float(out['sigma'].median()),
                float(((out['mu'] - true).abs() / true).median()))

    sigma0, err0 = evaluate()
    optim = torch.optim.Adam(sbl.parameters(), lr=1e-2)
    for step in range(30):
        fc, fp, obj, true = train[step % len(train)]
        out = sbl(fc, fp, objects=obj, **loss_fn_geo)
        loss = stereo_matching_loss(out['record'], true,
                                    torch.ones_like(true, dtype=torch.bool))
        optim.zero_grad()
        loss.backward()
        optim.step()
    sigma1, err1 = evaluate()
    assert sigma1 < 0.5 * sigma0, (sigma0, sigma1)
    assert err1 < 0.5 * err0 and err1 < 0.1, (err0, err1)


def test_stereo_matching_loss_module_reads_the_in_box_lidar_depth():
    # 1 image, a 2x2 grid at stride 2: object 0 holds cells 0 and 3
    objects = ObjectPixels(
        1, (2, 2), 2, pixel_index=torch.tensor([0, 3]),
        object_id=torch.tensor([0, 0]), image_index=torch.tensor([0]),
        label=torch.zeros(1).long(), group=torch.zeros(1).long(),
        box_hw=torch.full((1, 2), 0.5), box=torch.zeros(1, 4),
        score=torch.ones(1), gt_index=torch.tensor([0]))
    gt_depth = torch.zeros(1, 4, 4)
    gt_box = torch.full((1, 4, 4), -1, dtype=torch.long)
    gt_depth[0, 0, 1], gt_box[0, 0, 1] = 5.0, 0        # cell 0: 5 m, in box
    gt_depth[0, 3, 3], gt_box[0, 3, 3] = 7.0, 1        # cell 3: other box
    logits = torch.zeros(2, 3, requires_grad=True)
    stereo = dict(stereo_logits=torch.zeros(2, 56), record=[dict(
        object_pixel=torch.tensor([0, 1]),
        hypotheses=torch.tensor([[2.0, 4.0, 6.0]] * 2),
        log_prob=logits.log_softmax(1))])
    loss = StereoMatchingLoss(depth_bins=(2.0, 58.0, 1.0), loss_weight=2.0)(
        stereo, objects, gt_depth, gt_box)['loss_stereo']
    # only cell 0 is supervised (cell 3's point belongs to another box)
    torch.testing.assert_close(loss, torch.tensor(2.0 * math.log(3.0)))
    empty = dict(stereo_logits=torch.zeros(2, 56, requires_grad=True),
                 record=[])
    assert float(StereoMatchingLoss()(empty, objects, gt_depth, gt_box)
                 ['loss_stereo']) == 0.0
