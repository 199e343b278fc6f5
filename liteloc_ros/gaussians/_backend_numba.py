# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
CPU tile rasterizer compiled with numba: forward and backward kernels, parallel over tiles.

Private backend of :mod:`liteloc_ros.gaussians.rendering` (:func:`render_view`), the default on
CPU. The forward composites each tile front to back, Gaussian by Gaussian over the pixels of
its ellipse, and remembers each pixel's final transmittance and the end of its contributing run;
the backward walks the run back to front over the same pixels (3DGS), recovering transmittances
by division, and writes one gradient row per (tile, Gaussian) intersection, so threads never
write the same memory; the rows are then summed per Gaussian with ``index_add_``. Without
autograd every step runs compiled: projection, binning, and a splat kernel that composites the
field's normalised features (cached per feature tensor) and normalises its result.
Kernels are cached on disk (``cache=True``), so numba compiles them once per machine (per float
type), and release the GIL (``nogil``), so other Python threads run while they do.
"""

import numba
import numpy as np
import torch
from torch import Tensor
from torch.utils.weak import WeakIdKeyDictionary

from ._backend_torch import median_depth
from ._tile_pipeline import _empty_output, render_tiles
from .constants import ALPHA_MAX, ALPHA_MIN, MEDIAN_T, T_MIN
from .gaussian_field import GaussianField
from .render_types import RenderInfo, RenderOutput

# Rows of [intersections, channels] gradient buffers processed per backward chunk (memory cap).
_BWD_CHUNK_ELEMS = 1 << 24


@numba.njit(cache=True, fastmath={'contract'})
def _ellipse_rows(v, ca, cb, cc, pmax, i0, i1):  # pragma: no cover - compiled
    """
    Rows ``[ia, ib]`` of ``i0..i1`` whose pixel centres may lie in ``d^T conic d <= 2 pmax``.

    Also returns ``det``; ``ia > ib`` when the Gaussian reaches no pixel (or is degenerate).
    The half height ``sqrt(2 pmax cov_yy)`` gets a little slack for round-off; the exact
    per-pixel test is done by the caller.
    """
    det = ca * cc - cb * cb
    if not (pmax > 0 and det > 0 and ca > 0):
        return 1, 0, det
    ey = np.sqrt(2.0 * pmax * ca / det) * (1 + 1e-4) + 1e-3
    return max(int(np.ceil(v - ey - 0.5)), i0), min(int(np.floor(v + ey - 0.5)), i1), det


@numba.njit(cache=True, fastmath={'contract'})
def _row_span(u, dy, ca, cb, det, pmax, j0, j1):  # pragma: no cover - compiled
    """
    Columns ``[ja, jb]`` of ``j0..j1`` where row offset ``dy`` may meet the ellipse.

    Solves ``a dx^2 + 2 b dy dx + c dy^2 = 2 pmax`` for dx, with slack; ``ja > jb`` when the
    row misses it.
    """
    disc = dy * dy * (cb * cb - det) + 2.0 * ca * pmax
    if disc < 0:
        return 1, 0
    root = np.sqrt(disc) * (1 + 1e-4) + 1e-3 * ca
    return (max(int(np.ceil(u - 0.5 + (-cb * dy - root) / ca)), j0),
            min(int(np.floor(u - 0.5 + (-cb * dy + root) / ca)), j1))


@numba.njit(parallel=True, nogil=True, cache=True, fastmath={'contract'})
def _forward_kernel(means2d, conics, opac, colors, isect_ids, offsets, width, height, ts,
                    order, out, t_final, last):  # pragma: no cover - compiled
    """
    Composite every tile front to back and keep each pixel's backward state.

    Gaussian by Gaussian over the rows and column spans of its alpha >= 1/255 ellipse, with
    each pixel's channel sums in a tile-local block: a pixel sees the same Gaussians in the
    same order as in a per-pixel loop over the tile's run. Per pixel it writes the composite,
    the final transmittance and ``last``, one past the index (into ``isect_ids``) of its last
    contribution (the tile's start when nothing contributes). Arithmetic in the channels'
    dtype; tiles in the given ``order``.
    """
    tiles_x = (width + ts - 1) // ts
    n_ch = colors.shape[1]
    ft = colors.dtype.type
    a_min, a_max, t_min, one = ft(ALPHA_MIN), ft(ALPHA_MAX), ft(T_MIN), ft(1.0)
    for q in numba.prange(order.shape[0]):
        t = order[q]
        s, e = offsets[t], offsets[t + 1]
        if s == e:
            continue
        i0, j0 = (t // tiles_x) * ts, (t % tiles_x) * ts
        th, tw = min(ts, height - i0), min(ts, width - j0)
        acc = np.zeros((th * tw, n_ch), dtype=colors.dtype)
        trans = np.ones(th * tw, dtype=colors.dtype)
        end = np.full(th * tw, s, dtype=np.int64)
        alive = np.ones(th * tw, dtype=np.bool_)
        n_alive = th * tw
        for k in range(s, e):
            g = isect_ids[k]
            u, v = means2d[g, 0], means2d[g, 1]
            ca, cb, cc = conics[g, 0], conics[g, 1], conics[g, 2]
            o = opac[g]
            pmax = ft(np.log(max(o / a_min, ft(1e-30))) + ft(1e-6))
            ia, ib, det = _ellipse_rows(v, ca, cb, cc, pmax, i0, i0 + th - 1)
            col = colors[g]
            for i in range(ia, ib + 1):
                dy = ft(i + 0.5) - v
                ja, jb = _row_span(u, dy, ca, cb, det, pmax, j0, j0 + tw - 1)
                for j in range(ja, jb + 1):
                    p = (i - i0) * tw + (j - j0)
                    if not alive[p]:
                        continue
                    dx = ft(j + 0.5) - u
                    power = ft(0.5) * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
                    if power < 0 or power > pmax:
                        continue
                    a = o * np.exp(-power)
                    if a < a_min:
                        continue
                    a = min(a, a_max)
                    test_t = trans[p] * (one - a)
                    if test_t < t_min:
                        alive[p] = False
                        n_alive -= 1
                        continue
                    w = a * trans[p]
                    row = acc[p]
                    for c in range(n_ch):
                        row[c] += w * col[c]
                    trans[p] = test_t
                    end[p] = k + 1
            if n_alive == 0:
                break
        for p in range(th * tw):
            i, j = i0 + p // tw, j0 + p % tw
            for c in range(n_ch):
                out[i, j, c] = acc[p, c]
            t_final[i, j] = trans[p]
            last[i, j] = end[p]


@numba.njit(inline='always', cache=True)
def _splat_gaussian(u, v, ca, cb, cc, o, col, z, i0, j0, th, tw, acc, trans, zs, ws, md,
                    alive, row_alive):  # pragma: no cover - compiled
    """
    Blend one Gaussian into a tile's blocks, over the pixels of its alpha >= 1/255 ellipse.

    The inner step of :func:`_forward_splat_kernel`: rows ``i0 .. i0 + th - 1`` and columns
    ``j0 .. j0 + tw - 1`` of the tile, only rows with unsaturated pixels, each row's exact span
    plus a little slack (the per-pixel test is the pixel-major kernel's). Updates in place the
    tile-local channel sums ``acc``, transmittances ``trans``, depth and weight sums ``zs`` and
    ``ws``, median depths ``md`` and the saturation state ``alive`` / ``row_alive``.

    :return: how many of the tile's pixels this Gaussian saturated.
    """
    ft = trans.dtype.type
    a_min, a_max, t_min, t_med = ft(ALPHA_MIN), ft(ALPHA_MAX), ft(T_MIN), ft(MEDIAN_T)
    half, one, two = ft(0.5), ft(1.0), ft(2.0)
    n_ch = acc.shape[1]
    saturated = 0
    pmax = ft(np.log(max(o / a_min, ft(1e-30))) + ft(1e-6))
    det = ca * cc - cb * cb
    if not (pmax > 0 and det > 0 and ca > 0):
        return saturated
    # rows of d^T conic d <= 2 pmax (half height sqrt(2 pmax cov_yy)), with slack
    ey = np.sqrt(two * pmax * ca / det) * ft(1 + 1e-4) + ft(1e-3)
    ia = max(int(np.ceil(v - ey - half)), i0)
    ib = min(int(np.floor(v + ey - half)), i0 + th - 1)
    inv_a, k1, k2 = one / ca, cb * cb - det, two * ca * pmax
    for i in range(ia, ib + 1):
        if row_alive[i - i0] == 0:
            continue
        dy = ft(i) + half - v
        # span of this row: a dx^2 + 2 b dy dx + c dy^2 - 2 pmax <= 0
        disc = dy * dy * k1 + k2
        if disc < 0:
            continue
        root = np.sqrt(disc) * ft(1 + 1e-4) + ft(1e-3) * ca
        ja = max(int(np.ceil(u - half + (-cb * dy - root) * inv_a)), j0)
        jb = min(int(np.floor(u - half + (-cb * dy + root) * inv_a)), j0 + tw - 1)
        for j in range(ja, jb + 1):
            p = (i - i0) * tw + (j - j0)
            if not alive[p]:
                continue
            dx = ft(j) + half - u
            power = half * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
            if power < 0 or power > pmax:
                continue
            a = o * np.exp(-power)
            if a < a_min:
                continue
            a = min(a, a_max)
            test_t = trans[p] * (one - a)
            if test_t < t_min:
                alive[p] = False
                saturated += 1
                row_alive[i - i0] -= 1
                continue
            w = a * trans[p]
            row = acc[p]
            for c in range(n_ch):
                row[c] += w * col[c]
            zs[p] += w * z
            ws[p] += w
            if test_t < t_med <= trans[p]:
                md[p] = z
            trans[p] = test_t
    return saturated


@numba.njit(inline='always', cache=True)
def _store_splat_tile(acc, zs, ws, md, i0, j0, th, tw, normalise, out, zsum, wsum,
                      zmed):  # pragma: no cover - compiled
    """
    Write a tile's blocks into the images, as :func:`_forward_splat_kernel` describes.

    With ``normalise``: the L2-normalised channel sums, the expected depth (zero where nothing
    is hit) and the alpha; without: the channel, depth and weight sums.
    """
    ft = acc.dtype.type
    one, zero = ft(1.0), ft(0.0)
    n_ch = acc.shape[1]
    for p in range(th * tw):
        i, j = i0 + p // tw, j0 + p % tw
        row = acc[p]
        wsum[i, j] = ws[p]
        zmed[i, j] = md[p]
        if normalise:
            sq = zero
            for c in range(n_ch):
                sq += row[c] * row[c]
            inv = one / max(np.sqrt(sq), ft(1e-12))
            for c in range(n_ch):
                out[i, j, c] = row[c] * inv
            zsum[i, j] = zs[p] / ws[p] if ws[p] > 0 else zero
        else:
            for c in range(n_ch):
                out[i, j, c] = row[c]
            zsum[i, j] = zs[p]


@numba.njit(parallel=True, nogil=True, cache=True, fastmath={'contract'})
def _forward_splat_kernel(means2d, conics, opac, colors, rows, depths, isect_ids, offsets,
                          width, height, ts, order, normalise, out, zsum, wsum, zmed
                          ):  # pragma: no cover - compiled
    """
    Composite like :func:`_forward_kernel` (no backward state), Gaussian by Gaussian.

    Each tile walks its depth-sorted run once and visits, row by row, only the pixels inside a
    Gaussian's alpha >= 1/255 ellipse (its exact span plus a little slack; the per-pixel test
    is the pixel-major kernel's) and only rows with unsaturated pixels, instead of testing
    every Gaussian of the run at every pixel of the tile (:func:`_splat_gaussian`). A pixel
    sees the same Gaussians in the same order; the arithmetic is done in the channels' dtype
    with fused multiply-adds, so the results agree to that dtype's round-off. A tile stops once
    all its pixels are saturated. Visible Gaussian ``m`` blends ``colors[rows[m]]`` and
    ``depths[m]`` (so the field's normalised features are read in place, not gathered per
    render); ``out`` [H, W, C] receives the channel sums, ``zsum`` and ``wsum`` [H, W] the
    depth and weight sums, or, with ``normalise``, ``out`` the L2-normalised sums, ``zsum``
    the expected depth (zero where nothing is hit) and ``wsum`` the alpha; ``zmed`` [H, W] the
    depth of the Gaussian at which the transmittance first falls below ``MEDIAN_T`` (zero
    where it never does). Tiles are processed in the given ``order`` (interleaved, so that the
    threads' static shares of the image cost about the same).
    """
    tiles_x = (width + ts - 1) // ts
    n_ch = colors.shape[1]
    ft = colors.dtype.type
    for q in numba.prange(order.shape[0]):
        t = order[q]
        s, e = offsets[t], offsets[t + 1]
        i0, j0 = (t // tiles_x) * ts, (t % tiles_x) * ts
        th, tw = min(ts, height - i0), min(ts, width - j0)
        acc = np.zeros((th * tw, n_ch), dtype=ft)
        trans = np.ones(th * tw, dtype=ft)
        zs = np.zeros(th * tw, dtype=ft)
        ws = np.zeros(th * tw, dtype=ft)
        md = np.zeros(th * tw, dtype=ft)
        alive = np.ones(th * tw, dtype=np.bool_)
        row_alive = np.full(th, tw, dtype=np.int64)
        n_alive = th * tw
        for k in range(s, e):
            g = isect_ids[k]
            n_alive -= _splat_gaussian(means2d[g, 0], means2d[g, 1], conics[g, 0], conics[g, 1],
                                       conics[g, 2], opac[g], colors[rows[g]], depths[g], i0,
                                       j0, th, tw, acc, trans, zs, ws, md, alive, row_alive)
            if n_alive == 0:
                break
        _store_splat_tile(acc, zs, ws, md, i0, j0, th, tw, normalise, out, zsum, wsum, zmed)


@numba.njit(parallel=True, nogil=True, cache=True, fastmath={'contract', 'reassoc'})
def _backward_kernel(means2d, conics, opac, colors, isect_ids, offsets, width, height, ts,
                     t_final, last, grad_out, order, base,
                     d_means, d_conics, d_opac, d_colors):  # pragma: no cover - compiled
    """
    Gradients of :func:`_forward_kernel`'s composite, one row per intersection.

    Walks each tile's run back to front, Gaussian by Gaussian over the same pixels as the
    forward, and gives each pixel its contributions in reverse order (3DGS: the transmittance
    recovered by division, the sum of the later contributions carried per pixel). Row
    ``k - base`` of the outputs belongs to intersection ``k``, so threads never write the same
    memory. Tiles in the given ``order`` (those of one chunk).
    """
    tiles_x = (width + ts - 1) // ts
    n_ch = colors.shape[1]
    ft = colors.dtype.type
    a_min, a_max, one, half = ft(ALPHA_MIN), ft(ALPHA_MAX), ft(1.0), ft(0.5)
    for q in numba.prange(order.shape[0]):
        t = order[q]
        s, e = offsets[t], offsets[t + 1]
        if s == e:
            continue
        i0, j0 = (t // tiles_x) * ts, (t % tiles_x) * ts
        th, tw = min(ts, height - i0), min(ts, width - j0)
        trans = np.empty(th * tw, dtype=colors.dtype)
        later = np.zeros(th * tw, dtype=colors.dtype)
        end = np.empty(th * tw, dtype=np.int64)
        k_max = s
        for p in range(th * tw):
            trans[p] = t_final[i0 + p // tw, j0 + p % tw]
            end[p] = last[i0 + p // tw, j0 + p % tw]
            k_max = max(k_max, end[p])
        for k in range(k_max - 1, s - 1, -1):
            g = isect_ids[k]
            u, v = means2d[g, 0], means2d[g, 1]
            ca, cb, cc = conics[g, 0], conics[g, 1], conics[g, 2]
            o = opac[g]
            pmax = ft(np.log(max(o / a_min, ft(1e-30))) + ft(1e-6))
            ia, ib, det = _ellipse_rows(v, ca, cb, cc, pmax, i0, i0 + th - 1)
            col = colors[g]
            r = k - base
            dcol = d_colors[r]
            g_op, g_a, g_b, g_c, g_u, g_v = ft(0), ft(0), ft(0), ft(0), ft(0), ft(0)
            for i in range(ia, ib + 1):
                dy = ft(i + 0.5) - v
                ja, jb = _row_span(u, dy, ca, cb, det, pmax, j0, j0 + tw - 1)
                for j in range(ja, jb + 1):
                    p = (i - i0) * tw + (j - j0)
                    if k >= end[p]:
                        continue
                    dx = ft(j + 0.5) - u
                    power = half * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
                    if power < 0 or power > pmax:
                        continue
                    gauss = np.exp(-power)
                    raw = o * gauss
                    if raw < a_min:
                        continue
                    a = min(raw, a_max)
                    T = trans[p] / (one - a)
                    trans[p] = T
                    w = a * T
                    gpix = grad_out[i, j]
                    gc = ft(0)
                    for c in range(n_ch):
                        gc += gpix[c] * col[c]
                    for c in range(n_ch):
                        dcol[c] += w * gpix[c]
                    if raw <= a_max:
                        d_a = gc * T - later[p] / (one - a)
                        g_op += d_a * gauss
                        d_pow = -d_a * a
                        g_a += half * d_pow * dx * dx
                        g_b += d_pow * dx * dy
                        g_c += half * d_pow * dy * dy
                        g_u -= d_pow * (ca * dx + cb * dy)
                        g_v -= d_pow * (cb * dx + cc * dy)
                    later[p] += gc * w
            d_opac[r] = g_op
            d_conics[r, 0], d_conics[r, 1], d_conics[r, 2] = g_a, g_b, g_c
            d_means[r, 0], d_means[r, 1] = g_u, g_v


_SUPPORT = 2.0 * np.sqrt(2.0 * np.log(255.0))


@numba.njit(inline='always', cache=True)
def _project_axis(R, j00, j02, j11, j12, r0, r1, r2, sc):  # pragma: no cover - compiled
    """Image-plane column ``J R (r sc)`` of one scaled local axis ``r`` of a Gaussian."""
    w0 = (R[0, 0] * r0 + R[0, 1] * r1 + R[0, 2] * r2) * sc
    w1 = (R[1, 0] * r0 + R[1, 1] * r1 + R[1, 2] * r2) * sc
    w2 = (R[2, 0] * r0 + R[2, 1] * r1 + R[2, 2] * r2) * sc
    return j00 * w0 + j02 * w2, j11 * w1 + j12 * w2


@numba.njit(parallel=True, nogil=True, cache=True)
def _project_kernel(means, quats, log_scales, logits, R, t, intr, width, height, near, far,
                    eps2d, m2d, con, op, depth, ext, keep):  # pragma: no cover - compiled
    fx, fy, cx, cy = intr[0], intr[1], intr[2], intr[3]
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    lxn, lxp = cx / fx + 0.3 * tan_x, (width - cx) / fx + 0.3 * tan_x
    lyn, lyp = cy / fy + 0.3 * tan_y, (height - cy) / fy + 0.3 * tan_y
    nl, nt = np.sqrt(fx * fx + cx * cx), np.sqrt(fy * fy + cy * cy)
    nr = np.sqrt(fx * fx + (width - cx) ** 2)
    nb = np.sqrt(fy * fy + (height - cy) ** 2)
    for n in numba.prange(means.shape[0]):
        keep[n] = False
        mx, my, mz = means[n, 0], means[n, 1], means[n, 2]
        x = R[0, 0] * mx + R[0, 1] * my + R[0, 2] * mz + t[0]
        y = R[1, 0] * mx + R[1, 1] * my + R[1, 2] * mz + t[1]
        z = R[2, 0] * mx + R[2, 1] * my + R[2, 2] * mz + t[2]
        if not (z > near and z < far):
            continue
        smax = max(log_scales[n, 0], max(log_scales[n, 1], log_scales[n, 2]))
        rad = _SUPPORT * np.exp(smax)
        if (fx * x + cx * z < -rad * nl or -fx * x + (width - cx) * z < -rad * nr
                or fy * y + cy * z < -rad * nt or -fy * y + (height - cy) * z < -rad * nb):
            continue
        qn = np.sqrt(quats[n, 0] ** 2 + quats[n, 1] ** 2 + quats[n, 2] ** 2 + quats[n, 3] ** 2)
        qn = max(qn, 1e-12)
        qw, qx, qy, qz = quats[n, 0] / qn, quats[n, 1] / qn, quats[n, 2] / qn, quats[n, 3] / qn
        tx = z * min(max(x / z, -lxn), lxp)
        ty = z * min(max(y / z, -lyn), lyp)
        j00, j02 = fx / z, -fx * tx / (z * z)
        j11, j12 = fy / z, -fy * ty / (z * z)
        # B = J R Rq diag(s), one column per local axis (scalars, no per-Gaussian arrays)
        s0, s1, s2 = np.exp(log_scales[n, 0]), np.exp(log_scales[n, 1]), np.exp(log_scales[n, 2])
        b00, b10 = _project_axis(R, j00, j02, j11, j12, 1 - 2 * (qy * qy + qz * qz),
                                 2 * (qx * qy + qw * qz), 2 * (qx * qz - qw * qy), s0)
        b01, b11 = _project_axis(R, j00, j02, j11, j12, 2 * (qx * qy - qw * qz),
                                 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz + qw * qx), s1)
        b02, b12 = _project_axis(R, j00, j02, j11, j12, 2 * (qx * qz + qw * qy),
                                 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy), s2)
        cxx = b00 * b00 + b01 * b01 + b02 * b02 + eps2d
        cxy = b00 * b10 + b01 * b11 + b02 * b12
        cyy = b10 * b10 + b11 * b11 + b12 * b12 + eps2d
        det = cxx * cyy - cxy * cxy
        o = 1.0 / (1.0 + np.exp(-logits[n]))
        thr = 2.0 * np.log(max(255.0 * o, 1e-30))
        if not (det > 0 and thr > 0):
            continue
        u, v = fx * x / z + cx, fy * y / z + cy
        ex = np.sqrt(thr * cxx) * (1 + 1e-5) + 1e-5
        ey = np.sqrt(thr * cyy) * (1 + 1e-5) + 1e-5
        if not (u + ex >= 0.5 and u - ex <= width - 0.5
                and v + ey >= 0.5 and v - ey <= height - 0.5):
            continue
        keep[n] = True
        m2d[n, 0], m2d[n, 1] = u, v
        con[n, 0], con[n, 1], con[n, 2] = cyy / det, -cxy / det, cxx / det
        op[n], depth[n] = o, z
        ext[n, 0], ext[n, 1] = ex, ey


def project(field: GaussianField, K: Tensor, T_cw: Tensor, width: int, height: int,
            near: float, far: float, eps2d: float):
    """
    Cull and EWA-project Gaussians without autograd (the inference path).

    Same computation and contract as :func:`liteloc_ros.gaussians._tile_pipeline.project`,
    fused into one pass over the Gaussians (float64 inside); equal depths keep the field's
    order.

    :return: dict of ids, means2d, conics, opac, depths, ext, in depth order, in the dtype of
        the field's means
    """
    means = field.means
    R, t = T_cw[:3, :3], T_cw[:3, 3]
    intr = [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]
    n = means.shape[0]
    dt = _np(means).dtype
    m2d, con, ext = np.empty((n, 2), dt), np.empty((n, 3), dt), np.empty((n, 2))
    op, depth, keep = np.empty(n, dt), np.empty(n, dt), np.empty(n, dtype=np.bool_)
    _project_kernel(_np(means), _np(field.quats), _np(field.log_scales),
                    _np(field.opacity_logits), _np(R.double()), _np(t.double()),
                    np.asarray(intr, dtype=np.float64), width, height, near, far, eps2d,
                    m2d, con, op, depth, ext, keep)
    ids = _depth_order(np.nonzero(keep)[0], depth)
    return {'ids': torch.from_numpy(ids), 'means2d': torch.from_numpy(m2d[ids]),
            'conics': torch.from_numpy(con[ids]), 'opac': torch.from_numpy(op[ids]),
            'depths': torch.from_numpy(depth[ids]), 'ext': torch.from_numpy(ext[ids])}


def _depth_order(ids: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """
    Sort ``ids`` by ``depth[ids]``, ties by id (the order of a stable argsort).

    For float32 depths, which are positive here, the depth's bits and the id form one int64
    key that the default (unstable, much faster) sort orders the same way; float64 depths take
    the stable argsort.
    """
    if depth.dtype != np.float32 or ids.shape[0] >= 1 << 32:
        return ids[np.argsort(depth[ids], kind='stable')]
    key = depth[ids].view(np.int32).astype(np.int64) << 32
    key |= ids
    key.sort()
    return key & 0xFFFFFFFF


@numba.njit(nogil=True, cache=True)
def _bin_kernel(m2d, ext, width, height, ts):  # pragma: no cover - compiled
    tiles_x = (width + ts - 1) // ts
    n_tiles = tiles_x * ((height + ts - 1) // ts)
    m = m2d.shape[0]
    rect = np.empty((m, 4), dtype=np.int64)
    counts = np.zeros(n_tiles + 1, dtype=np.int64)
    for g in range(m):
        j0 = int(min(max(np.ceil(m2d[g, 0] - ext[g, 0] - 0.5), 0), width - 1)) // ts
        j1 = int(min(max(np.floor(m2d[g, 0] + ext[g, 0] - 0.5), 0), width - 1)) // ts
        i0 = int(min(max(np.ceil(m2d[g, 1] - ext[g, 1] - 0.5), 0), height - 1)) // ts
        i1 = int(min(max(np.floor(m2d[g, 1] + ext[g, 1] - 0.5), 0), height - 1)) // ts
        rect[g, 0], rect[g, 1], rect[g, 2], rect[g, 3] = j0, j1, i0, i1
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                counts[i * tiles_x + j + 1] += 1
    offsets = np.cumsum(counts)
    fill = offsets[:-1].copy()
    ids = np.empty(offsets[-1], dtype=np.int64)
    for g in range(m):
        for i in range(rect[g, 2], rect[g, 3] + 1):
            for j in range(rect[g, 0], rect[g, 1] + 1):
                tile = i * tiles_x + j
                ids[fill[tile]] = g
                fill[tile] += 1
    return ids, offsets


def bin_tiles(means2d: Tensor, ext: Tensor, width: int, height: int, tile_size: int):
    """
    Counting-sort binning; same contract as :func:`._backend_torch.bin_tiles`.

    :return: (isect ids [I] int64, tile offsets [T + 1] int64)
    """
    ids, offsets = _bin_kernel(_np(means2d.double()), _np(ext.double()), width, height,
                               tile_size)
    return torch.from_numpy(ids), torch.from_numpy(offsets)


def _np(t: Tensor) -> np.ndarray:
    """Contiguous numpy view of a CPU tensor."""
    return t.detach().contiguous().numpy()


def _tile_order(t0: int, t1: int) -> np.ndarray:
    """
    Tiles ``t0..t1-1`` in the order that gives each thread an interleaved share.

    numba splits a ``prange`` into contiguous blocks, one per thread; neighbouring tiles cost
    about the same, so thread k gets tiles k, k + threads, ... instead.
    """
    n = t1 - t0
    return t0 + np.argsort(np.arange(n) % numba.get_num_threads(), kind='stable')


class RasterizeNumba(torch.autograd.Function):
    """Front-to-back compositing of binned Gaussians; see :func:`rasterize`."""

    @staticmethod
    def forward(ctx, means2d: Tensor, conics: Tensor, opac: Tensor, colors: Tensor,
                isect_ids: Tensor, offsets: Tensor, width: int, height: int,
                tile_size: int) -> Tensor:
        dtype = colors.dtype
        means2d, conics, opac = (x.to(dtype) for x in (means2d, conics, opac))
        out = np.zeros((height, width, colors.shape[1]), dtype=_np(colors).dtype)
        t_final = np.ones((height, width), dtype=out.dtype)
        last = np.zeros((height, width), dtype=np.int64)
        args = tuple(_np(x) for x in (means2d, conics, opac, colors, isect_ids, offsets))
        _forward_kernel(*args, width, height, tile_size, _tile_order(0, offsets.shape[0] - 1),
                        out, t_final, last)
        ctx.save_for_backward(means2d, conics, opac, colors, isect_ids, offsets,
                              torch.from_numpy(t_final), torch.from_numpy(last))
        ctx.dims = (width, height, tile_size)
        return torch.from_numpy(out)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        means2d, conics, opac, colors, isect_ids, offsets, t_final, last = ctx.saved_tensors
        width, height, ts = ctx.dims
        arrs = tuple(_np(x) for x in (means2d, conics, opac, colors, isect_ids, offsets))
        g = _np(grad_out.to(colors.dtype))
        tf, la = _np(t_final), _np(last)
        n_ch = colors.shape[1]
        d_means, d_conics = torch.zeros_like(means2d), torch.zeros_like(conics)
        d_opac, d_colors = torch.zeros_like(opac), torch.zeros_like(colors)
        off = offsets.tolist()
        n_tiles = len(off) - 1
        rows = max(1, _BWD_CHUNK_ELEMS // max(1, n_ch))
        t0 = 0
        while t0 < n_tiles:
            t1 = t0 + 1
            while t1 < n_tiles and off[t1 + 1] - off[t0] <= rows:
                t1 += 1
            base, n = off[t0], off[t1] - off[t0]
            if n > 0:
                dm = np.zeros((n, 2), dtype=arrs[0].dtype)
                dc = np.zeros((n, 3), dtype=dm.dtype)
                do = np.zeros(n, dtype=dm.dtype)
                dcol = np.zeros((n, n_ch), dtype=dm.dtype)
                _backward_kernel(*arrs, width, height, ts, tf, la, g, _tile_order(t0, t1),
                                 base, dm, dc, do, dcol)
                ids = isect_ids[base:base + n]
                d_means.index_add_(0, ids, torch.from_numpy(dm))
                d_conics.index_add_(0, ids, torch.from_numpy(dc))
                d_opac.index_add_(0, ids, torch.from_numpy(do))
                d_colors.index_add_(0, ids, torch.from_numpy(dcol))
            t0 = t1
        return d_means, d_conics, d_opac, d_colors, None, None, None, None, None


def rasterize(means2d: Tensor, conics: Tensor, opac: Tensor, colors: Tensor,
              isect_ids: Tensor, offsets: Tensor, width: int, height: int,
              tile_size: int) -> Tensor:
    """
    Composite binned, depth-sorted Gaussians front to back (CPU tensors).

    Same arguments, shapes and result as :func:`._backend_torch.rasterize`, its reference.
    """
    return RasterizeNumba.apply(means2d, conics, opac, colors, isect_ids, offsets,
                                width, height, tile_size)


def rasterize_inference(means2d: Tensor, conics: Tensor, opac: Tensor, colors: Tensor,
                        isect_ids: Tensor, offsets: Tensor, width: int, height: int,
                        tile_size: int) -> Tensor:
    """
    :func:`rasterize` without autograd, Gaussian by Gaussian (:func:`_forward_splat_kernel`).

    Same contract as :func:`rasterize` and the same values up to round-off.
    """
    c = _np(colors)
    m = c.shape[0]
    out = np.empty((height, width, c.shape[1]), dtype=c.dtype)
    zsum, wsum, zmed = (np.empty((height, width), c.dtype) for _ in range(3))
    args = tuple(_np(x.to(colors.dtype)) for x in (means2d, conics, opac))
    _forward_splat_kernel(*args, c, np.arange(m), np.zeros(m, c.dtype), _np(isect_ids),
                          _np(offsets), width, height, tile_size,
                          _tile_order(0, offsets.shape[0] - 1), False, out, zsum, wsum, zmed)
    return torch.from_numpy(out)


class _NormalisedFeatures:
    """
    The L2-normalised features of a field's feature tensor, computed once per version of it.

    They depend only on the map, so the inference path reuses them across renders; a new
    tensor, or any in-place change of it (its version counter), recomputes them. Tensors made
    under ``torch.inference_mode()`` have no version counter and are never cached.
    """

    def __init__(self):
        self._cache = WeakIdKeyDictionary()

    def __call__(self, features: Tensor) -> np.ndarray:
        """
        Return the rows of ``features`` divided by their norms.

        :param features: a field's raw features [N, D]
        :return: the normalised rows as a contiguous array [N, D]
        """
        f = features.detach()
        if features.is_inference():
            # made under torch.inference_mode(): no version counter, so edits are invisible
            return _normalise_rows(f)
        key = (features._version, features.data_ptr(), tuple(features.shape), features.dtype)
        hit = self._cache.get(features)
        if hit is not None and hit[0] == key:
            return hit[1]
        value = _normalise_rows(f)
        self._cache[features] = (key, value)
        return value


def _normalise_rows(f: Tensor) -> np.ndarray:
    """Rows of ``f`` divided by their norms (at least 1e-12), as a contiguous array."""
    return (f / f.norm(dim=-1, keepdim=True).clamp_min(1e-12)).contiguous().numpy()


_normalised_features = _NormalisedFeatures()


def _render_inference(field: GaussianField, K: Tensor, T_cw: Tensor, width: int,
                      height: int, near: float, far: float, eps2d: float,
                      tile_size: int, median: bool) -> RenderOutput:
    """Render one view without autograd: compiled projection, binning and compositing."""
    proj = project(field, K, T_cw, width, height, near, far, eps2d)
    if proj['ids'].shape[0] == 0:
        out = _empty_output(field, width, height, 'numba', tile_size)
        if median:
            out.median_depth = out.depth.clone()
        return out
    m2d, con, op = (_np(proj[k]) for k in ('means2d', 'conics', 'opac'))
    isect_ids, offsets = _bin_kernel(m2d.astype(np.float64), _np(proj['ext']), width, height,
                                     tile_size)
    colors = _normalised_features(field.features)
    dt = colors.dtype
    feats = np.empty((height, width, colors.shape[1]), dt)
    depth, alpha, zmed = (np.empty((height, width), dt) for _ in range(3))
    _forward_splat_kernel(m2d.astype(dt, copy=False), con.astype(dt, copy=False),
                          op.astype(dt, copy=False), colors, _np(proj['ids']),
                          _np(proj['depths']).astype(dt, copy=False), isect_ids, offsets,
                          width, height, tile_size, _tile_order(0, offsets.shape[0] - 1), True,
                          feats, depth, alpha, zmed)
    info = RenderInfo(width, height, 'numba', field.num, proj['ids'], proj['means2d'],
                      torch.ceil(proj['ext']).int(), proj['depths'], proj['conics'],
                      proj['opac'], int(isect_ids.shape[0]), tile_size)
    return RenderOutput(torch.from_numpy(feats), torch.from_numpy(depth),
                        torch.from_numpy(alpha), info,
                        torch.from_numpy(zmed) if median else None)


def render_view(field: GaussianField, K: Tensor, T_cw: Tensor, width: int, height: int,
                near: float, far: float, eps2d: float, tile_size: int,
                median: bool = False) -> RenderOutput:
    """
    Render one view; same contract as :func:`._backend_torch.render_view` (CPU tensors).

    With autograd the projection, colours and normalisation are torch's (differentiable) and
    the compositing is the pixel-major kernel pair; without, every step is compiled and
    compositing walks each tile Gaussian by Gaussian (:func:`_forward_splat_kernel`), reading
    the field's normalised features from a cache; the splat kernel also gives the median depth,
    which the autograd path takes from the torch reference (:func:`median_depth`).
    """
    needs_grad = torch.is_grad_enabled() and (
        T_cw.requires_grad or any(v.requires_grad for v in field.tensors().values()))
    if not needs_grad:
        return _render_inference(field, K, T_cw, width, height, near, far, eps2d, tile_size,
                                 median)
    out = render_tiles(field, K, T_cw, width, height, near, far, eps2d, tile_size, 'numba',
                       bin_tiles=bin_tiles, rasterize=rasterize)
    if median:
        out.median_depth = median_depth(out.info, tile_size)
    return out
