# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Compiled CPU kernels of dense matching (numba), private to :mod:`.matching`.

Each kernel computes exactly what the torch reference in :mod:`.matching` computes (same
candidates, same tie-breaking: the first maximum wins), in float64 where the reference
uses float32, so the matches agree except at near-ties. They work on the maps in place: no
gathered copies of windows or shifted grids, which dominated the torch versions' time.
Kernels are cached on disk (``cache=True``) and release the GIL (``nogil``), so another
Python thread (a node's executor) runs beside them. The dot products use ``reassoc`` / ``contract``
fast-math only, so infinities and NaNs keep their IEEE meaning.
"""

import numba
import numpy as np

_FAST = {'reassoc', 'contract', 'nsz', 'arcp'}
_NINF = -np.inf


@numba.njit(parallel=True, nogil=True, cache=True, fastmath=_FAST)
def local_scores(q, r, valid, h, w, radius, temperature, s):  # pragma: no cover - compiled
    """
    ``s[k, i] = <q_i, r_(i + off_k)> / T`` for every offset k of the window, -inf outside.

    Offsets are ordered ``(dy, dx)`` row-major, ``dy, dx`` in ``[-radius, radius]``. The scores
    are stored offset-major so that every pass of :func:`local_mnn` reads them sequentially.

    :param q: query grid ``[h w, D]`` float32; :param r: rendered grid ``[h w, D]``;
    :param valid: rendered cells that may be matched ``[h w]``; :param s: output ``[K, h w]``
    """
    n = 2 * radius + 1
    d = q.shape[1]
    for i in numba.prange(h):
        for k in range(n * n):
            dy, dx = k // n - radius, k % n - radius
            a = i + dy
            for j in range(w):
                b = j + dx
                qi = i * w + j
                if a < 0 or a >= h or b < 0 or b >= w or not valid[a * w + b]:
                    s[k, qi] = _NINF
                    continue
                rj = a * w + b
                acc = np.float32(0.0)
                for c in range(d):
                    acc += q[qi, c] * r[rj, c]
                s[k, qi] = acc / temperature


@numba.njit(parallel=True, nogil=True, cache=True)
def _local_lse(e, h, w, radius, sh_r, sh_c, lr, lc):  # pragma: no cover - compiled
    """Row and column log-sum-exps from exponentials ``e = exp(s - shift)`` ``[K, h w]``."""
    n = 2 * radius + 1
    for a in numba.prange(h):
        zr = np.zeros(w)
        zc = np.zeros(w)
        for k in range(n * n):
            dy, dx = k // n - radius, k % n - radius
            i = a - dy
            for b in range(w):
                zr[b] += e[k, a * w + b]
                j = b - dx
                if 0 <= i < h and 0 <= j < w:
                    zc[b] += e[k, i * w + j]
        for b in range(w):
            qi = a * w + b
            if zr[b] > 0:
                lr[qi] = sh_r[qi] + np.log(zr[b])
            if zc[b] > 0:
                lc[qi] = sh_c[qi] + np.log(zc[b])


@numba.njit(parallel=True, nogil=True, cache=True)
def _local_lse_exact(s, h, w, radius, lr, lc):  # pragma: no cover - compiled
    """Row and column log-sum-exps of scores ``[K, h w]``, each shifted by its own maximum."""
    n = 2 * radius + 1
    m = h * w
    sh_r = np.full(m, _NINF)
    sh_c = np.full(m, _NINF)
    for a in numba.prange(h):
        for k in range(n * n):
            dy, dx = k // n - radius, k % n - radius
            i = a - dy
            for b in range(w):
                qi = a * w + b
                sh_r[qi] = max(sh_r[qi], s[k, qi])
                j = b - dx
                if 0 <= i < h and 0 <= j < w:
                    sh_c[qi] = max(sh_c[qi], s[k, i * w + j])
    for a in numba.prange(h):
        zr = np.zeros(w)
        zc = np.zeros(w)
        for k in range(n * n):
            dy, dx = k // n - radius, k % n - radius
            i = a - dy
            for b in range(w):
                qi = a * w + b
                v = s[k, qi]
                if v != _NINF:
                    zr[b] += np.exp(v - sh_r[qi])
                j = b - dx
                if 0 <= i < h and 0 <= j < w:
                    v = s[k, i * w + j]
                    if v != _NINF:
                        zc[b] += np.exp(v - sh_c[qi])
        for b in range(w):
            qi = a * w + b
            if zr[b] > 0:
                lr[qi] = sh_r[qi] + np.log(zr[b])
            if zc[b] > 0:
                lc[qi] = sh_c[qi] + np.log(zc[b])


@numba.njit(parallel=True, nogil=True, cache=True)
def local_mnn(s, h, w, radius, min_conf, out_r, out_conf, out_keep):  # pragma: no cover
    """
    Dual-softmax MNN over the local scores of :func:`local_scores`.

    Row softmax over a query cell's candidates, column softmax over the query cells that see a
    rendered cell (query cell (a - dy, b - dx) sees rendered cell (a, b) through the offset
    (dy, dx)); ``log P = 2 s - lse_row - lse_col``. Writes per query cell the matched rendered
    cell, its probability and whether the pair is mutual, finite and confident. Every pass
    runs offset by offset along grid rows, so memory is read sequentially. The exponentials
    are float32, computed once, shifted by the largest score; when the scores span more than 80
    (a temperature far below the cosine range) they are float64, shifted by each row's and
    column's own maximum.
    """
    n = 2 * radius + 1
    kk = n * n
    m = h * w
    smax, smin = _NINF, np.inf
    for k in range(kk):
        for qi in range(m):
            v = s[k, qi]
            if v != _NINF:
                smax = max(smax, v)
                smin = min(smin, v)
    lr = np.full(m, _NINF)
    lc = np.full(m, _NINF)
    if smax - smin < 80.0:
        # one float32 exponential per score, shifted by the largest (exp(-80) is normal)
        e = np.empty((kk, m), dtype=np.float32)
        for k in numba.prange(kk):
            for qi in range(m):
                v = s[k, qi]
                e[k, qi] = np.exp(np.float32(v - smax)) if v != _NINF else np.float32(0.0)
        _local_lse(e, h, w, radius, np.full(m, smax), np.full(m, smax), lr, lc)
    elif smax != _NINF:
        _local_lse_exact(s, h, w, radius, lr, lc)
    best_k = np.full(m, -1, dtype=np.int64)    # per query cell
    best_kc = np.full(m, -1, dtype=np.int64)   # per rendered cell
    for a in numba.prange(h):
        bv_r = np.full(w, _NINF)
        bv_c = np.full(w, _NINF)
        for k in range(kk):
            dy, dx = k // n - radius, k % n - radius
            i = a - dy
            for b in range(w):
                qi = a * w + b
                v = s[k, qi]                   # query cell (a, b) -> (a + dy, b + dx)
                if v != _NINF:
                    v = 2.0 * v - lr[qi] - lc[(a + dy) * w + b + dx]
                    if v > bv_r[b]:
                        bv_r[b] = v
                        best_k[qi] = k
                j = b - dx                     # rendered cell (a, b) <- (a - dy, b - dx)
                if 0 <= i < h and 0 <= j < w:
                    v = s[k, i * w + j]
                    if v != _NINF:
                        v = 2.0 * v - lr[i * w + j] - lc[qi]
                        if v > bv_c[b]:
                            bv_c[b] = v
                            best_kc[qi] = k
        for b in range(w):
            qi = a * w + b
            bk = best_k[qi]
            out_keep[qi] = False
            if bk < 0:
                continue
            out_r[qi] = (a + bk // n - radius) * w + b + bk % n - radius
            out_conf[qi] = np.exp(bv_r[b])
    for qi in numba.prange(m):
        bk = best_k[qi]
        if bk >= 0:
            out_keep[qi] = best_kc[out_r[qi]] == bk and out_conf[qi] >= min_conf


@numba.njit(inline='always', cache=True)
def _window_similarity(qf, rf, qi0, qj0, ri0, rj0, big_w, big_h, s, n, rext,
                       sim):  # pragma: no cover - compiled
    """
    Dot products of one query window with one bordered rendered window (:func:`fine_windows`).

    Writes into arrays of the caller: an inlined kernel returning arrays costs their reference
    counts, which is a few per cent of the whole at a window side of 2.

    :param rext: out: the rendered pixel of each bordered-window cell ``[n n]`` (clamped to the
        map).
    :param sim: out: each query window pixel's dot products with them ``[s s, n n]``.
    """
    ss = s * s
    d = qf.shape[1]
    qpix = np.empty(ss, dtype=np.int64)
    for a in range(ss):
        qpix[a] = (qi0 + a // s) * big_w + qj0 + a % s
    for e in range(n * n):
        y = min(max(ri0 + e // n, 0), big_h - 1)
        x = min(max(rj0 + e % n, 0), big_w - 1)
        rext[e] = y * big_w + x
    for a in range(ss):
        for e in range(n * n):
            acc = np.float32(0.0)
            for c in range(d):
                acc += qf[qpix[a], c] * rf[rext[e], c]
            sim[a, e] = acc


@numba.njit(inline='always', cache=True)
def _window_probabilities(sim, rext, rvalid, s, border, n, inv_t, core,
                          p):  # pragma: no cover - compiled
    """
    Dual-softmax probabilities of a window pair from its similarities (:func:`fine_windows`).

    :param core: out: the bordered-window cell of each core (unbordered) rendered pixel
        ``[s s]``.
    :param p: out, zeros on entry: row softmax times column softmax of ``sim / T`` over the
        core ``[s s, s s]``, zero at invalid rendered pixels.
    """
    ss = s * s
    for b in range(ss):
        core[b] = (b // s + border) * n + b % s + border
    # corr[a, b] = sim[a, core[b]] / T, -inf at invalid rendered pixels
    corr = np.empty((ss, ss))
    ok = np.empty(ss, dtype=np.bool_)
    for b in range(ss):
        ok[b] = rvalid[rext[core[b]]]
        for a in range(ss):
            corr[a, b] = sim[a, core[b]] * inv_t if ok[b] else _NINF
    # softmax over rendered pixels (rows) and over query pixels (columns)
    row_mx = np.full(ss, _NINF)
    col_mx = np.full(ss, _NINF)
    for a in range(ss):
        for b in range(ss):
            if corr[a, b] > row_mx[a]:
                row_mx[a] = corr[a, b]
            if corr[a, b] > col_mx[b]:
                col_mx[b] = corr[a, b]
    row_z = np.zeros(ss)
    col_z = np.zeros(ss)
    for a in range(ss):
        for b in range(ss):
            if ok[b]:
                row_z[a] += np.exp(corr[a, b] - row_mx[a])
                col_z[b] += np.exp(corr[a, b] - col_mx[b])
    for a in range(ss):
        for b in range(ss):
            if ok[b]:
                p[a, b] = (np.exp(corr[a, b] - row_mx[a]) / row_z[a]
                           * np.exp(corr[a, b] - col_mx[b]) / col_z[b])


@numba.njit(inline='always', cache=True)
def _window_matches(p, sim, rext, core, n, m, min_conf, subpixel, out_keep, out_r, out_conf,
                    out_off):  # pragma: no cover - compiled
    """
    Mutual nearest neighbours of a window pair's probabilities, into row ``m`` of the outputs.

    The first maximum wins; with ``subpixel``, each kept pair's offset (within +-0.5 pixel)
    is the parabola vertex through the similarities of its two neighbours on each axis,
    where the similarity curves down and the neighbours are not clamped copies of it.
    """
    ss = p.shape[0]
    best_r = np.zeros(ss, dtype=np.int64)
    for b in range(ss):
        bv = p[0, b]
        for a in range(1, ss):
            if p[a, b] > bv:
                bv, best_r[b] = p[a, b], a
    for a in range(ss):
        bc, bv = 0, p[a, 0]
        for b in range(1, ss):
            if p[a, b] > bv:
                bc, bv = b, p[a, b]
        keep = best_r[bc] == a and bv > 0 and bv >= min_conf
        out_keep[m, a] = keep
        if not keep:
            continue
        e = core[bc]
        out_r[m, a] = rext[e]
        out_conf[m, a] = bv
        out_off[m, a, 0] = 0.0
        out_off[m, a, 1] = 0.0
        if subpixel:
            s0, p0 = sim[a, e], rext[e]
            for axis in range(2):
                step = 1 if axis == 0 else n
                sm, sp = sim[a, e - step], sim[a, e + step]
                curv = sm - 2 * s0 + sp
                if curv < 0 and rext[e - step] != p0 and rext[e + step] != p0:
                    off = 0.5 * (sm - sp) / min(curv, np.float32(-1e-12))
                    out_off[m, a, axis] = min(max(off, -0.5), 0.5)


@numba.njit(parallel=True, nogil=True, cache=True, fastmath=_FAST)
def fine_windows(qf, rf, rvalid, q_cells, r_cells, w, s, border, inv_t, min_conf,
                 subpixel, out_keep, out_r, out_conf, out_off):  # pragma: no cover - compiled
    """
    Window dual-softmax + MNN (and sub-pixel offsets) under each coarse match.

    One match per thread: its windows' similarities (:func:`_window_similarity`), their
    probabilities (:func:`_window_probabilities`) and mutual matches
    (:func:`_window_matches`).

    :param qf: query fine map ``[H W, D]``; :param rf: rendered fine map ``[H W, D]``;
    :param rvalid: rendered pixels that may be matched ``[H W]``;
    :param q_cells: / :param r_cells: coarse cells of the matches ``[M]``, grid ``w`` wide;
    :param s: window side; :param border: bordered-window margin (1 with sub-pixel, else 0);
    :param inv_t: inverse temperature;
    outputs per (match, query window pixel) ``[M, s s]``: kept, rendered pixel, probability,
    sub-pixel offset ``[M, s s, 2]``
    """
    big_w = w * s
    big_h = rf.shape[0] // big_w
    n = s + 2 * border
    for m in numba.prange(q_cells.shape[0]):
        qi0, qj0 = (q_cells[m] // w) * s, (q_cells[m] % w) * s
        ri0, rj0 = (r_cells[m] // w) * s - border, (r_cells[m] % w) * s - border
        rext = np.empty(n * n, dtype=np.int64)
        sim = np.empty((s * s, n * n), dtype=np.float32)
        _window_similarity(qf, rf, qi0, qj0, ri0, rj0, big_w, big_h, s, n, rext, sim)
        core = np.empty(s * s, dtype=np.int64)
        p = np.zeros((s * s, s * s))
        _window_probabilities(sim, rext, rvalid, s, border, n, inv_t, core, p)
        _window_matches(p, sim, rext, core, n, m, min_conf, subpixel, out_keep, out_r,
                        out_conf, out_off)


@numba.njit(parallel=True, nogil=True, cache=True)
def _grid_nearest(x, c, cell, x0, y0, gw, gh, start, order, out):  # pragma: no cover
    """Exact nearest centroid (4D) of every point, searching centroid grid rings outwards."""
    n = x.shape[0]
    for p in numba.prange(n):
        gx = min(max(int((x[p, 0] - x0) / cell), 0), gw - 1)
        gy = min(max(int((x[p, 1] - y0) / cell), 0), gh - 1)
        best, arg = np.inf, -1
        ring = 0
        while True:
            for cy in range(gy - ring, gy + ring + 1):
                if cy < 0 or cy >= gh:
                    continue
                on_edge_y = cy == gy - ring or cy == gy + ring
                for cx in range(gx - ring, gx + ring + 1):
                    if cx < 0 or cx >= gw or not (on_edge_y or cx == gx - ring or
                                                  cx == gx + ring):
                        continue
                    g = cy * gw + cx
                    for t in range(start[g], start[g + 1]):
                        j = order[t]
                        d = 0.0
                        for a in range(4):
                            e = x[p, a] - c[j, a]
                            d += e * e
                        if d < best or (d == best and j < arg):
                            best, arg = d, j
            # every centroid beyond this ring is at least ring * cell away in the plane
            lb = ring * cell
            if arg >= 0 and lb * lb > best:
                break
            if ring > gw + gh:
                break
            ring += 1
        out[p] = arg


@numba.njit(nogil=True, cache=True)
def kmeans_grid(x, c, iters, assign):  # pragma: no cover - compiled
    """
    Lloyd's K-means in 4D whose nearest-centroid search uses a grid on the first two axes.

    The search is exact (ties go to the lower centroid index): a grid ring is left out only
    when its distance in the plane of axes 0-1 already exceeds the best 4D distance found.
    Empty clusters keep their centroid.

    :param x: points ``[N, 4]`` float64; :param c: initial centroids ``[K, 4]``, updated in
        place; :param iters: Lloyd iterations; :param assign: output, nearest centroid of every
        point after the last update ``[N]``
    """
    k = c.shape[0]
    for it in range(iters + 1):
        x0, y0 = c[:, 0].min(), c[:, 1].min()
        span = max(c[:, 0].max() - x0, c[:, 1].max() - y0, 1e-9)
        # about two centroids per cell on a square grid over the centroids' extent
        cell = max(span / max(np.sqrt(k / 2.0), 1.0), span * 1e-6)
        gw = int(span / cell) + 1
        gh = gw
        cnt = np.zeros(gw * gh + 1, dtype=np.int64)
        cid = np.empty(k, dtype=np.int64)
        for j in range(k):
            gx = min(int((c[j, 0] - x0) / cell), gw - 1)
            gy = min(int((c[j, 1] - y0) / cell), gh - 1)
            cid[j] = gy * gw + gx
            cnt[cid[j] + 1] += 1
        start = np.cumsum(cnt)
        fill = start[:-1].copy()
        order = np.empty(k, dtype=np.int64)
        for j in range(k):
            order[fill[cid[j]]] = j
            fill[cid[j]] += 1
        _grid_nearest(x, c, cell, x0, y0, gw, gh, start, order, assign)
        if it == iters:
            break
        sums = np.zeros((k, 4))
        num = np.zeros(k, dtype=np.int64)
        for p in range(x.shape[0]):
            j = assign[p]
            num[j] += 1
            for a in range(4):
                sums[j, a] += x[p, a]
        for j in range(k):
            if num[j] > 0:
                for a in range(4):
                    c[j, a] = sums[j, a] / num[j]
