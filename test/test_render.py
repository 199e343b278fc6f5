# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Renderer tests against a brute-force reference written here.

The reference composites every pixel with every Gaussian in float64 (sorted by depth, no
tiles, no culling beyond the near/far planes) and differentiates with autograd; every backend
of the renderer's table that runs on CPU must match its forward values and its gradients for
all Gaussian parameters, and every other backend must agree with the torch backend where it
runs.
"""

from dataclasses import replace
import math

from liteloc_ros.gaussians._backend_torch import median_depth
from liteloc_ros.gaussians.gaussian_field import GaussianField
from liteloc_ros.gaussians.rendering import available, BACKENDS as TABLE, has_numba, render
import numpy as np
import pytest
import torch

#: Backends of the renderer's table that run on CPU tensors here.
BACKENDS = [name for name, spec in TABLE.items()
            if spec.device in (None, 'cpu') and available(name)]
#: How each backend is compared with the torch backend: (tile size, tolerance, reference
#: alpha above which features are compared, None: everywhere). gsplat bounds its Gaussians by
#: 3 sigma instead of the exact alpha >= 1/255 box, so faint fringes differ.
AGREEMENT = {'numba': (8, 1e-5, None), 'gsplat': (16, 2e-2, 0.5)}


def make_camera(width, height, f_scale=1.0):
    """Pinhole K for an image, focal ~ image width, principal point near the centre."""
    f = width * f_scale
    return np.array([[f, 0.0, width / 2 + 0.3], [0.0, f * 1.05, height / 2 - 0.2], [0, 0, 1]])


def look_pose(yaw_deg=0.0, t=(0.0, 0.0, 0.0)):
    """World-to-camera pose: rotation about the camera y axis and a translation."""
    a = math.radians(yaw_deg)
    T = np.eye(4)
    T[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
    T[:3, 3] = t
    return T


def make_field(n, dim, seed=0, dtype=torch.float64, z=(2.0, 5.0), spread=1.2,
               log_scale=(-3.0, -1.8)):
    """Seeded random Gaussians in front of the identity camera."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(n, 3, generator=g, dtype=torch.float64)
    means = torch.stack([(u[:, 0] - 0.5) * 2 * spread, (u[:, 1] - 0.5) * 2 * spread * 0.75,
                         z[0] + u[:, 2] * (z[1] - z[0])], -1)
    lo, hi = log_scale
    return GaussianField(
        means=means,
        quats=torch.randn(n, 4, generator=g, dtype=torch.float64),
        log_scales=lo + (hi - lo) * torch.rand(n, 3, generator=g, dtype=torch.float64),
        opacity_logits=2.0 * torch.randn(n, generator=g, dtype=torch.float64),
        features=torch.randn(n, dim, generator=g, dtype=torch.float64)).to(dtype=dtype)


def reference(field, K, T_cw, width, height, near=0.01, far=1000.0, eps2d=0.3,
              median=False):
    """
    Brute force: every pixel x every Gaussian, float64, autograd for the gradients.

    With ``median``, also the median depth (the depth of the blended Gaussian after which the
    transmittance first falls below 0.5, zero where it never does).
    """
    K = torch.as_tensor(K, dtype=torch.float64)
    T = torch.as_tensor(T_cw, dtype=torch.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    p = field.means @ T[:3, :3].T + T[:3, 3]
    keep = (p[:, 2] > near) & (p[:, 2] < far)
    p = p[keep]
    x, y, z = p.unbind(-1)
    q = field.quats[keep]
    q = q / q.norm(dim=-1, keepdim=True)
    w_, x_, y_, z_ = q.unbind(-1)
    Rq = torch.stack([
        torch.stack([1 - 2 * (y_ ** 2 + z_ ** 2), 2 * (x_ * y_ - w_ * z_),
                     2 * (x_ * z_ + w_ * y_)], -1),
        torch.stack([2 * (x_ * y_ + w_ * z_), 1 - 2 * (x_ ** 2 + z_ ** 2),
                     2 * (y_ * z_ - w_ * x_)], -1),
        torch.stack([2 * (x_ * z_ - w_ * y_), 2 * (y_ * z_ + w_ * x_),
                     1 - 2 * (x_ ** 2 + y_ ** 2)], -1)], -2)
    S2 = torch.diag_embed(torch.exp(2 * field.log_scales[keep]))
    cov3 = Rq @ S2 @ Rq.transpose(1, 2)
    cov_cam = T[:3, :3] @ cov3 @ T[:3, :3].T
    lim_x = (cx / fx + 0.3 * width / (2 * fx), (width - cx) / fx + 0.3 * width / (2 * fx))
    lim_y = (cy / fy + 0.3 * height / (2 * fy), (height - cy) / fy + 0.3 * height / (2 * fy))
    tx = z * torch.clamp(x / z, -lim_x[0], lim_x[1])
    ty = z * torch.clamp(y / z, -lim_y[0], lim_y[1])
    J = torch.zeros(p.shape[0], 2, 3, dtype=torch.float64)
    J[:, 0, 0], J[:, 0, 2] = fx / z, -fx * tx / z ** 2
    J[:, 1, 1], J[:, 1, 2] = fy / z, -fy * ty / z ** 2
    cov2 = J @ cov_cam @ J.transpose(1, 2) + eps2d * torch.eye(2, dtype=torch.float64)
    conic = torch.linalg.inv(cov2)
    mean2 = torch.stack([fx * x / z + cx, fy * y / z + cy], -1)
    opac = torch.sigmoid(field.opacity_logits[keep])
    feat = field.features[keep]
    feat = feat / feat.norm(dim=-1, keepdim=True)
    order = torch.argsort(z.detach())
    mean2, conic, opac, feat, z = mean2[order], conic[order], opac[order], feat[order], z[order]
    jj, ii = torch.meshgrid(torch.arange(width), torch.arange(height), indexing='xy')
    pix = torch.stack([jj + 0.5, ii + 0.5], -1).reshape(-1, 2).to(torch.float64)   # [P, 2]
    d = pix[:, None, :] - mean2[None]                                               # [P, M, 2]
    power = 0.5 * torch.einsum('pmi,mij,pmj->pm', d, conic, d)
    raw = opac[None] * torch.exp(-power)
    alpha = torch.where((raw >= 1 / 255) & (power >= 0), raw.clamp(max=0.99),
                        torch.zeros_like(raw))
    t_incl = torch.cumprod(1 - alpha, dim=1)
    t_excl = torch.cat([torch.ones_like(t_incl[:, :1]), t_incl[:, :-1]], 1)
    w = alpha * t_excl * (t_incl.detach() >= 1e-4)
    acc = w.sum(1)
    fsum = w @ feat
    feats = fsum / fsum.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    depth = torch.where(acc > 0, (w @ z) / torch.where(acc > 0, acc, torch.ones_like(acc)),
                        torch.zeros_like(acc))
    out = (feats.reshape(height, width, -1), depth.reshape(height, width),
           acc.reshape(height, width))
    if not median:
        return out
    cross = (t_excl >= 0.5) & (t_incl < 0.5) & (t_incl >= 1e-4)
    med = torch.where(cross, z.detach()[None].expand_as(alpha), torch.zeros_like(alpha)).sum(1)
    return out + (med.detach().reshape(height, width),)


def loss_of(feats, depth, alpha, seed=1):
    """Return a random linear functional of all outputs (exercises every output gradient)."""
    g = torch.Generator().manual_seed(seed)
    wf = torch.randn(feats.shape, generator=g, dtype=torch.float64)
    wd = torch.randn(depth.shape, generator=g, dtype=torch.float64)
    wa = torch.randn(alpha.shape, generator=g, dtype=torch.float64)
    return ((feats.double() * wf).sum() + (depth.double() * wd).sum()
            + (alpha.double() * wa).sum())


def grads(field, fn):
    """Gradients of the random loss w.r.t. every field tensor for a render function."""
    f = field.clone().requires_grad_(True)
    outs = fn(f)
    loss_of(*outs[:3]).backward()
    return outs, {k: (v.grad if v.grad is not None else torch.zeros_like(v))
                  for k, v in f.tensors().items()}


def check_against_reference(field, K, T, width, height, backend, rtol=1e-7, atol=1e-9,
                            tile_size=None, **kw):
    """Compare values and gradients of one backend with the brute-force reference."""
    (rf, rd, ra), rg = grads(field, lambda f: reference(f, K, T, width, height, **kw))

    def run(f):
        out = render(f, K, T, width, height, backend=backend, tile_size=tile_size, **kw)
        return out.features, out.depth, out.alpha, out
    (bf, bd, ba, out), bg = grads(field, run)
    assert bf.shape == (height, width, field.dim)
    torch.testing.assert_close(ba.double(), ra, rtol=rtol, atol=atol)
    torch.testing.assert_close(bd.double(), rd, rtol=rtol, atol=atol * 10)
    torch.testing.assert_close(bf.double(), rf, rtol=rtol, atol=atol)
    for k in rg:
        scale = max(1.0, float(rg[k].abs().max()))
        torch.testing.assert_close(bg[k].double(), rg[k], rtol=rtol, atol=atol * scale,
                                   msg=lambda m, k=k: f'gradient of {k}: {m}')
    return out, ra


@pytest.mark.parametrize('backend', BACKENDS)
@pytest.mark.parametrize('tile_size', [4, 16])
def test_matches_reference_float64(backend, tile_size):
    field = make_field(120, 8, seed=3)
    K = make_camera(40, 30)
    T = look_pose(4.0, (0.05, -0.02, 0.1))
    out, ra = check_against_reference(field, K, T, 40, 30, backend, tile_size=tile_size)
    ra = ra.detach()
    assert float(ra.max()) > 0.5 and float((ra > 0).float().mean()) > 0.5, 'scene too empty'
    info = out.info
    assert info.means2d.grad is not None and info.means2d.grad.shape == (info.means2d.shape)
    assert torch.all(info.depths[1:] >= info.depths[:-1])
    assert info.n_isect > 0 and info.radii.dtype == torch.int32


@pytest.mark.parametrize('backend', BACKENDS)
def test_custom_dilation_matches_reference(backend):
    field = make_field(80, 6, seed=21)
    K, T = make_camera(32, 24), look_pose(-3.0, (0.02, 0.0, 0.05))
    check_against_reference(field, K, T, 32, 24, backend, eps2d=2.7)


@pytest.mark.parametrize('backend', BACKENDS)
def test_scaled_dilation_reproduces_the_coarse_render(backend):
    # A field fitted at one resolution, rendered k times finer with eps2d * k^2, must give the
    # coarse render back at the coarse pixel centres; the unscaled dilation gives a sharper,
    # different image there (the localizer renders finer than the training grid).
    field = make_field(150, 8, seed=5, dtype=torch.float32, log_scale=(-4.0, -3.0))
    w, h, k = 24, 18, 4
    K = make_camera(w, h)
    Kf = K * np.array([[k], [k], [1.0]])
    T = look_pose(2.0)
    with torch.no_grad():
        coarse = render(field, K, T, w, h, backend=backend)
        errors = []
        for eps2d in (0.3 * k * k, 0.3):
            fine = render(field, Kf, T, w * k, h * k, backend=backend, eps2d=eps2d)
            # a coarse pixel centre lies between the middle 2x2 fine pixels of its block
            c = slice(k // 2 - 1, k // 2 + 1)
            mid = fine.features.reshape(h, k, w, k, -1)[:, c, :, c].mean((1, 3))
            hit = coarse.alpha > 0.5
            cos = (torch.nn.functional.normalize(mid, dim=-1) * coarse.features).sum(-1)
            errors.append(float((1 - cos[hit]).mean()))
    assert errors[0] < 0.01 and errors[1] > 3 * errors[0], errors


@pytest.mark.parametrize('backend', BACKENDS)
def test_opaque_scene_clamp_and_early_termination(backend):
    field = make_field(300, 6, seed=21, log_scale=(-2.0, -1.2))
    field.opacity_logits[::2] = 6.0               # sigmoid(6) > 0.99: clamped alphas
    _, ra = check_against_reference(field, make_camera(32, 24), look_pose(), 32, 24, backend)
    assert float((ra.detach() > 0.999).float().mean()) > 0.2, 'no early termination exercised'


@pytest.mark.parametrize('backend', BACKENDS)
def test_float32_close_to_reference(backend):
    field = make_field(150, 16, seed=5)
    K, T = make_camera(32, 24), look_pose(-3.0)
    (rf, rd, ra), rg = grads(field, lambda f: reference(f, K, T, 32, 24))

    def run(f):
        out = render(f, K, T, 32, 24, backend=backend)
        return out.features, out.depth, out.alpha
    (bf, bd, ba), bg = grads(field.to(dtype=torch.float32), run)
    assert bf.dtype == torch.float32
    torch.testing.assert_close(ba.double(), ra, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(bf.double(), rf, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(bd.double(), rd, rtol=1e-4, atol=1e-3)
    for k in rg:
        scale = float(rg[k].abs().max())
        torch.testing.assert_close(bg[k].double(), rg[k], rtol=1e-3, atol=2e-3 * scale)


@pytest.mark.parametrize('backend', BACKENDS)
@pytest.mark.parametrize('dim', [1, 3, 64, 256])
def test_feature_dims(backend, dim):
    field = make_field(40, dim, seed=dim)
    check_against_reference(field, make_camera(20, 16), look_pose(), 20, 16, backend)


@pytest.mark.parametrize('backend', BACKENDS)
def test_behind_and_straddling_camera(backend):
    field = make_field(60, 4, seed=7, z=(-3.0, 3.0), spread=1.0, log_scale=(-2.5, -0.5))
    z = field.means[:, 2]
    assert bool((z < 0).any()) and bool(((z > 0) & (z < 0.3)).any())
    out, _ = check_against_reference(field, make_camera(24, 18), look_pose(), 24, 18, backend,
                                     near=0.2)
    assert bool((field.means[out.info.visible_ids, 2] > 0.2).all())


@pytest.mark.parametrize('backend', BACKENDS)
def test_degenerate_scales(backend):
    field = make_field(80, 5, seed=11, log_scale=(-2.5, -1.5))
    field.log_scales[:20] = -25.0                 # tiny: only the 0.3 px dilation remains
    field.log_scales[20:40, 2] = -25.0            # flat discs
    field.log_scales[40:50, :2] = -25.0           # needles
    check_against_reference(field, make_camera(24, 18), look_pose(2.0), 24, 18, backend)


@pytest.mark.parametrize('backend', BACKENDS)
def test_nothing_in_view(backend):
    field = make_field(30, 6, seed=2)
    f = field.clone().requires_grad_(True)
    out = render(f, make_camera(16, 12), look_pose(180.0), 16, 12, backend=backend)
    assert float(out.alpha.detach().abs().max()) == 0
    assert float(out.depth.detach().abs().max()) == 0
    assert float(out.features.detach().abs().max()) == 0 and out.info.visible_ids.numel() == 0
    loss_of(out.features, out.depth, out.alpha).backward()
    assert float(f.means.grad.abs().max()) == 0


@pytest.mark.parametrize('backend', BACKENDS)
def test_empty_field(backend):
    f = GaussianField.empty(7, dtype=torch.float64).requires_grad_(True)
    out = render(f, make_camera(16, 12), look_pose(), 16, 12, backend=backend)
    assert out.features.shape == (12, 16, 7) and out.depth.shape == (12, 16)
    assert float(out.alpha.sum()) == 0


@pytest.mark.parametrize('backend', BACKENDS)
def test_no_grad_matches_grad_path(backend):
    field = make_field(100, 12, seed=9, dtype=torch.float32)
    K, T = make_camera(36, 28), look_pose(1.0)
    with torch.no_grad():
        a = render(field, K, T, 36, 28, backend=backend)
    b = render(field.clone().requires_grad_(True), K, T, 36, 28, backend=backend)
    torch.testing.assert_close(a.features, b.features.detach())
    torch.testing.assert_close(a.depth, b.depth.detach())


def test_cpu_backends_cover_the_table():
    assert 'torch' in BACKENDS
    assert ('numba' in BACKENDS) == has_numba()
    assert set(AGREEMENT) == set(TABLE) - {'torch'}


@pytest.mark.parametrize('backend', [name for name in TABLE if name != 'torch'])
def test_backend_agrees_with_torch_float32(backend):
    if not available(backend):
        pytest.skip(f'backend {backend} cannot run here')
    tile_size, tol, min_alpha = AGREEMENT[backend]
    device = TABLE[backend].device or 'cpu'
    field = make_field(200, 32, seed=13, dtype=torch.float32).to(device=device)
    K, T = make_camera(40, 30), look_pose(-2.0)
    ref = render(field, K, T, 40, 30, backend='torch', tile_size=8)
    out = render(field, K, T, 40, 30, backend=backend, tile_size=tile_size)
    assert out.info.backend == backend and out.features.device == field.device
    hit = slice(None) if min_alpha is None else ref.alpha.detach() > min_alpha
    torch.testing.assert_close(out.features[hit], ref.features[hit], rtol=tol, atol=tol)
    torch.testing.assert_close(out.alpha, ref.alpha, rtol=tol, atol=tol)


def test_auto_and_explicit_backends_follow_the_table():
    field = make_field(20, 3, seed=1)
    out = render(field, make_camera(16, 12), look_pose(), 16, 12)
    assert out.info.backend == ('numba' if has_numba() else 'torch')
    for name, spec in TABLE.items():
        if spec.device not in (None, 'cpu'):
            with pytest.raises(ValueError, match=name):
                render(field, make_camera(16, 12), look_pose(), 16, 12, backend=name)


def test_pixel_centre_convention():
    # one small bright Gaussian on the optical axis lands on the pixel whose centre is (cx, cy)
    f = GaussianField(torch.tensor([[0.0, 0.0, 2.0]], dtype=torch.float64),
                      torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64),
                      torch.full((1, 3), -6.0, dtype=torch.float64),
                      torch.tensor([5.0], dtype=torch.float64),
                      torch.ones(1, 2, dtype=torch.float64))
    K = np.array([[20.0, 0, 7.5], [0, 20.0, 4.5], [0, 0, 1]])
    out = render(f, K, np.eye(4), 16, 10, backend='torch')
    i, j = np.unravel_index(int(out.alpha.argmax()), (10, 16))
    assert (i, j) == (4, 7)
    assert float(out.alpha[4, 6]) == pytest.approx(float(out.alpha[4, 8]), rel=1e-9)
    assert float(out.depth[4, 7]) == pytest.approx(2.0)


def test_pose_gradient_flows():
    field = make_field(60, 4, seed=4)
    T = torch.tensor(look_pose(1.0), requires_grad=True)
    out = render(field, make_camera(20, 16), T, 20, 16, backend='torch')
    loss_of(out.features, out.depth, out.alpha).backward()
    assert T.grad is not None and float(T.grad.abs().sum()) > 0


def test_bad_inputs():
    field = make_field(5, 2)
    with pytest.raises(ValueError):
        render(field, np.eye(2), np.eye(4), 8, 8)
    with pytest.raises(ValueError):
        render(field, make_camera(8, 8), np.eye(4), 0, 8)
    with pytest.raises(ValueError):
        render(field, make_camera(8, 8), np.eye(4), 8, 8, backend='opengl')
    with pytest.raises(ValueError):
        render(field, make_camera(8, 8), np.eye(4), 8, 8, eps2d=float('nan'))


@pytest.mark.skipif(not has_numba(), reason='numba not installed')
@pytest.mark.parametrize('dtype', [torch.float64, torch.float32])
@pytest.mark.parametrize('tile_size', [8, 16])
def test_numba_inference_compositing_equals_the_backward_kernel(dtype, tile_size):
    # the inference path composites without the backward state; every pixel must see the
    # same contributions as in the training kernel behind the gradients, saturated
    # (early-terminated) pixels included
    from liteloc_ros.gaussians import _backend_numba as nb
    from liteloc_ros.gaussians._tile_pipeline import blend_colors
    field = make_field(400, 6, seed=13, dtype=dtype, log_scale=(-2.5, -1.2))
    field.opacity_logits += 3.0
    K, T = make_camera(45, 37), look_pose(2.0)
    with torch.no_grad():
        Kt, Tt = (torch.as_tensor(x, dtype=dtype) for x in (K, T))
        proj = nb.project(field, Kt, Tt, 45, 37, 0.01, 1000.0, 0.3)
        ids, off = nb.bin_tiles(proj['means2d'], proj['ext'], 45, 37, tile_size)
        colors = blend_colors(field.features, proj['ids'], proj['depths'])
        args = (proj['means2d'], proj['conics'], proj['opac'], colors, ids, off, 45, 37,
                tile_size)
        a = nb.rasterize(*args)
        b = nb.rasterize_inference(*args)
    assert float(a[..., -1].max()) > 0.999          # some pixels saturate
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(a, b, atol=tol, rtol=tol)


def _inference_cases():
    """Seeded fields and views for the no-autograd path: (name, field, K, T, W, H, near)."""
    base = make_field(400, 64, seed=31, log_scale=(-2.6, -1.4))
    border = make_field(200, 8, seed=32, spread=2.0, log_scale=(-2.5, -1.5))
    behind = make_field(120, 8, seed=33, z=(-3.0, 3.0), spread=1.0, log_scale=(-2.5, -0.8))
    opaque = make_field(300, 16, seed=34, log_scale=(-2.0, -1.2))
    opaque.opacity_logits[::2] = 6.0
    sparse = make_field(6, 8, seed=35, log_scale=(-4.0, -3.5))
    return [('d64', base, make_camera(40, 30), look_pose(3.0), 40, 30, 0.01),
            ('image border', border, make_camera(36, 20), look_pose(-5.0), 36, 20, 0.01),
            ('behind camera', behind, make_camera(24, 18), look_pose(), 24, 18, 0.2),
            ('early termination', opaque, make_camera(32, 24), look_pose(), 32, 24, 0.01),
            ('empty tiles', sparse, make_camera(48, 40), look_pose(), 48, 40, 0.01),
            ('one pixel wide', base, make_camera(1, 30), look_pose(1.0), 1, 30, 0.01),
            ('one pixel high', base, make_camera(40, 1), look_pose(1.0), 40, 1, 0.01)]


@pytest.mark.skipif(not has_numba(), reason='numba not installed')
@pytest.mark.parametrize('dtype', [torch.float64, torch.float32])
@pytest.mark.parametrize('case', range(len(_inference_cases())),
                         ids=[c[0] for c in _inference_cases()])
def test_numba_inference_render_matches_reference(case, dtype):
    # the no-autograd path (compiled projection, depth order, cached normalised features,
    # fused normalisation) against the brute-force float64 reference: round-off in float64,
    # 1e-5 in float32 (features, depth, alpha)
    name, field, K, T, w, h, near = _inference_cases()[case]
    with torch.no_grad():
        rf, rd, ra = reference(field, K, T, w, h, near=near)
        out = render(field.to(dtype=dtype), K, T, w, h, backend='numba', near=near)
    assert out.features.dtype == dtype
    tol = 1e-9 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(out.alpha.double(), ra, rtol=tol, atol=tol)
    torch.testing.assert_close(out.depth.double(), rd, rtol=tol, atol=10 * tol)
    torch.testing.assert_close(out.features.double(), rf, rtol=tol, atol=tol)
    assert torch.all(out.info.depths[1:] >= out.info.depths[:-1])
    if name == 'early termination':
        assert float((ra > 0.999).float().mean()) > 0.2
    if name == 'empty tiles':
        assert float((ra == 0).float().mean()) > 0.5 and float(ra.max()) > 0.1
    if name == 'behind camera':
        assert bool((field.means[out.info.visible_ids, 2] > near).all())


def _assert_median_close(got, want, tol):
    # a pixel whose transmittance passes 0.5 within round-off may pick the neighbouring
    # Gaussian in float32: allow that at a few pixels, exact depths everywhere else
    same = torch.isclose(got.double(), want, rtol=tol, atol=tol)
    assert float((~same).float().mean()) <= (0.0 if tol < 1e-6 else 0.01)


@pytest.mark.parametrize('backend', ['torch', pytest.param('numba', marks=pytest.mark.skipif(
    not has_numba(), reason='numba not installed'))])
@pytest.mark.parametrize('grad', [False, True], ids=['no_grad', 'autograd'])
@pytest.mark.parametrize('dtype', [torch.float64, torch.float32])
@pytest.mark.parametrize('case', range(len(_inference_cases())),
                         ids=[c[0] for c in _inference_cases()])
def test_median_depth_matches_reference(case, dtype, grad, backend):
    # both paths of both CPU backends against the brute-force median: the first Gaussian
    # after which the transmittance is below 0.5 gives its centre's depth, zero where none
    name, field, K, T, w, h, near = _inference_cases()[case]
    with torch.no_grad():
        want = reference(field, K, T, w, h, near=near, median=True)[3]
    f = field.to(dtype=dtype)
    if grad:
        f = f.clone().requires_grad_()
    with torch.set_grad_enabled(grad):
        out = render(f, K, T, w, h, backend=backend, near=near, median_depth=True)
        plain = render(f, K, T, w, h, backend=backend, near=near)
    assert plain.median_depth is None
    assert out.median_depth.shape == (h, w) and not out.median_depth.requires_grad
    _assert_median_close(out.median_depth, want, 1e-9 if dtype == torch.float64 else 1e-5)
    torch.testing.assert_close(out.depth, plain.depth)
    if name in ('d64', 'early termination'):
        assert float((want > 0).float().mean()) > 0.3


def test_median_depth_is_the_first_surface():
    # two opaque walls at 2 m and 4 m, half the pixels see both: the expected depth mixes
    # them only where the front wall is thin, the median depth stays on the front wall
    n = 200
    rng = np.random.default_rng(3)
    xy = rng.uniform(-1.0, 1.0, (n, 2))
    means = np.concatenate([np.c_[xy, np.full(n, 2.0)], np.c_[2 * xy, np.full(n, 4.0)]])
    logits = np.r_[np.full(n, -1.0), np.full(n, 6.0)]
    quats = torch.tensor([[1.0, 0, 0, 0]] * 2 * n, dtype=torch.float64)
    field = GaussianField(means=torch.tensor(means), quats=quats,
                          log_scales=torch.full((2 * n, 3), -1.5, dtype=torch.float64),
                          opacity_logits=torch.tensor(logits),
                          features=torch.ones(2 * n, 4, dtype=torch.float64))
    K, T = make_camera(32, 24), look_pose()
    with torch.no_grad():
        out = render(field, K, T, 32, 24, backend='torch', median_depth=True)
    med = out.median_depth[out.median_depth > 0]
    assert med.numel() > 0.5 * 32 * 24
    assert bool(((med - 2.0).abs() < 1e-9).logical_or((med - 4.0).abs() < 1e-9).all())
    front = (out.median_depth - 2.0).abs() < 1e-9
    mixed = front & (out.depth > 2.1)
    assert bool(mixed.any()) and bool((out.depth[mixed] < 3.99).all())


@pytest.mark.skipif(not has_numba(), reason='numba not installed')
def test_numba_inference_depth_ties_keep_field_order():
    # Gaussians at exactly the same depth composite in field order, as a stable sort gives
    from liteloc_ros.gaussians import _backend_numba as nb
    depth = np.array([2.0, 1.0, 2.0, 1.0, 3.0, 2.0], dtype=np.float32)
    ids = np.array([0, 1, 2, 3, 4, 5])
    np.testing.assert_array_equal(nb._depth_order(ids, depth), [1, 3, 0, 2, 5, 4])
    np.testing.assert_array_equal(nb._depth_order(ids[[5, 2, 0]], depth), [0, 2, 5])
    np.testing.assert_array_equal(nb._depth_order(ids, depth.astype(np.float64)),
                                  [1, 3, 0, 2, 5, 4])


@pytest.mark.skipif(not has_numba(), reason='numba not installed')
def test_numba_inference_feature_cache_follows_the_field():
    # the normalised features are cached per feature tensor; an in-place edit or a new
    # tensor must show in the next render
    field = make_field(150, 8, seed=36, dtype=torch.float32)
    K, T = make_camera(24, 18), look_pose()
    with torch.no_grad():
        first = render(field, K, T, 24, 18, backend='numba').features.clone()
        field.features[:, 0] += 3.0
        edited = render(field, K, T, 24, 18, backend='numba').features
        ref = render(field, K, T, 24, 18, backend='torch').features
        torch.testing.assert_close(edited, ref, rtol=1e-5, atol=1e-5)
        assert float((edited - first).abs().max()) > 0.1
        field.features = -field.features
        flipped = render(field, K, T, 24, 18, backend='numba').features
        torch.testing.assert_close(flipped, -edited, rtol=1e-5, atol=1e-5)
    with torch.inference_mode():
        made = make_field(150, 8, seed=36, dtype=torch.float32)
        a = render(made, K, T, 24, 18, backend='numba').features.clone()
        made.features.mul_(-1.0)
        b = render(made, K, T, 24, 18, backend='numba').features
    torch.testing.assert_close(b, -a, rtol=1e-5, atol=1e-5)


def _edge_case_field(dtype):
    """Gaussians on and beyond the image border, opaque ones, and a region left empty."""
    field = make_field(500, 6, seed=17, dtype=torch.float64, log_scale=(-3.2, -2.2))
    m = field.means
    # no centre left of x = -0.1 z (u = 18 px), none reaching the first 8 columns: the tiles
    # there are empty
    keep = m[:, 0] > -0.1 * m[:, 2]
    field = field.subset(keep)
    # some centres just outside the right and bottom borders, reaching in
    field.means[:40, 0] = 0.62 * field.means[:40, 2]
    field.means[40:80, 1] = 0.4 * field.means[40:80, 2]
    field.opacity_logits[::3] = 6.0               # clamped alphas, saturated pixels
    return field.to(dtype=dtype)


@pytest.mark.skipif(not has_numba(), reason='numba not installed')
@pytest.mark.parametrize('dtype, tol', [(torch.float64, 1e-9), (torch.float32, 2e-4)])
@pytest.mark.parametrize('tile_size', [8, 16])
def test_numba_training_kernels_match_torch_backend_at_edges(dtype, tol, tile_size):
    # The numba training kernels composite Gaussian by Gaussian over ellipse spans; outputs and
    # gradients must equal the torch backend's (a per-pixel loop) with partial border tiles,
    # Gaussians centred outside the image, empty tiles and early-terminated pixels. Tolerance:
    # float64 round-off, and for float32 2e-4 relative to each tensor's largest value.
    field = _edge_case_field(dtype)
    w, h = 45, 37
    K, T = make_camera(w, h), look_pose(1.0)
    res = {}
    for backend in ('torch', 'numba'):
        def run(f, backend=backend):
            out = render(f, K, T, w, h, backend=backend, tile_size=tile_size)
            return out.features, out.depth, out.alpha, out
        res[backend] = grads(field, run)
    (tf, td, ta, tout), tg = res['torch']
    (nf, nd, na, nout), ng = res['numba']
    assert nout.info.n_isect == tout.info.n_isect
    assert float(ta.detach()[:, :8].max()) == 0.0, 'left tiles should be empty'
    assert float((ta.detach() > 0.999).float().mean()) > 0.01, 'no early termination'
    for a, b in ((nf, tf), (nd, td), (na, ta)):
        torch.testing.assert_close(a.detach(), b.detach(), rtol=tol, atol=tol * 10)
    for k in tg:
        scale = max(float(tg[k].abs().max()), 1e-12)
        torch.testing.assert_close(ng[k], tg[k], rtol=tol, atol=tol * scale,
                                   msg=lambda m, k=k: f'gradient of {k}: {m}')
    torch.testing.assert_close(nout.info.means2d.grad, tout.info.means2d.grad, rtol=tol,
                               atol=tol * float(tout.info.means2d.grad.abs().max()))


def test_gather_normalize_matches_autograd_of_normalize():
    # the fused gather-and-normalise of the tile pipeline (training path) against the two
    # autograd steps it replaces, a zero feature row (the norm's clamp) included
    from liteloc_ros.gaussians._tile_pipeline import blend_colors
    g = torch.Generator().manual_seed(4)
    feats = torch.randn(30, 7, generator=g, dtype=torch.float64)
    feats[5] = 0.0
    ids = torch.tensor([5, 2, 29, 11, 0, 17])
    depths = torch.rand(6, generator=g, dtype=torch.float64)
    w = torch.randn(6, 9, generator=g, dtype=torch.float64)
    grads_ = []
    for fn in (blend_colors, lambda f, i, d: torch.cat(
            [torch.nn.functional.normalize(f[i], dim=-1), d[:, None],
             torch.ones_like(d)[:, None]], -1)):
        f = feats.clone().requires_grad_(True)
        d = depths.clone().requires_grad_(True)
        out = fn(f, ids, d)
        (out * w).sum().backward()
        grads_.append((out.detach(), f.grad, d.grad))
    for a, b in zip(*grads_):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    assert float(grads_[0][1][5].abs().max()) > 0     # the clamped row still gets 1 / eps


def test_median_depth_of_gaussians_in_another_order():
    # the gsplat backend lists its Gaussians in packed order: sorted first, the same median
    name, field, K, T, w, h, near = _inference_cases()[0]
    with torch.no_grad():
        out = render(field, K, T, w, h, backend='torch', median_depth=True)
    info = out.info
    perm = torch.randperm(info.visible_ids.shape[0], generator=torch.Generator().manual_seed(0))
    shuffled = replace(info, visible_ids=info.visible_ids[perm], means2d=info.means2d[perm],
                       radii=info.radii[perm], depths=info.depths[perm],
                       conics=info.conics[perm], opacities=info.opacities[perm])
    torch.testing.assert_close(median_depth(shuffled, 8, in_depth_order=False),
                               out.median_depth)
