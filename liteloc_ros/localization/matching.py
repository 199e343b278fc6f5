# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Descriptor matching for localization: sparse (keypoints to landmarks) and dense (query to render).

- :func:`sparse_match`: cosine top-k landmarks per query keypoint, with a similarity floor, an
  optional ratio test on the descriptor distances and an optional mutual check.
- :func:`coarse_match`: all-vs-all matching of two coarse feature grids (the query descriptor
  map and the rendered feature map at the same 1/8 grid): dual-softmax of the correlation with a
  temperature, mutual nearest neighbours, a confidence floor.
- :func:`fine_match`: for every coarse match, dual-softmax + MNN between the ``s x s`` windows
  of the two full-resolution maps under the matched cells (STDLoc; integer pixels).
- :func:`lift_to_world`: rendered-side pixels to world points with the rendered depth.

All feature maps are channel-last ``[H, W, D]`` and L2-normalised along D. Pixel coordinates use
the +0.5 pixel-centre convention of ``docs/conventions.md``: cell ``(i, j)`` of a grid with
stride ``s`` covers pixels ``[s j, s j + s) x [s i, s i + s)``.
"""

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import torch
from torch import Tensor
import torch.nn.functional as F

from ..camera import Camera
from ..cpu import use_bf16
from ..geometry import invert_pose

try:
    from . import _kernels
except ImportError:  # numba is optional: the torch implementations below serve without it
    _kernels = None


@dataclass
class SparseMatches:
    """
    Keypoint-to-landmark matches.

    :param query_idx: index of the query keypoint [M]
    :param landmark_idx: index of the matched landmark [M]
    :param similarity: cosine similarity of the pair [M]
    """

    query_idx: Tensor
    landmark_idx: Tensor
    similarity: Tensor

    def __len__(self) -> int:
        return int(self.query_idx.numel())


@dataclass
class CoarseMatches:
    """
    Mutual nearest neighbours between two coarse grids of the same size ``h x w``.

    :param query_idx: flat cell index ``i * w + j`` in the query grid [M]
    :param rendered_idx: flat cell index in the rendered grid [M]
    :param confidence: dual-softmax probability of the pair [M]
    """

    query_idx: Tensor
    rendered_idx: Tensor
    confidence: Tensor

    def __len__(self) -> int:
        return int(self.query_idx.numel())


@dataclass
class DenseMatches:
    """
    Pixel-to-pixel matches between the query image and the rendered view (full resolution).

    :param query_uv: query pixel coordinates (+0.5 convention) [M, 2]
    :param rendered_uv: rendered-view pixel coordinates [M, 2]
    :param confidence: fine dual-softmax probability [M]
    """

    query_uv: Tensor
    rendered_uv: Tensor
    confidence: Tensor

    def __len__(self) -> int:
        return int(self.query_uv.shape[0])


def _check_map(name: str, x: Tensor) -> None:
    if x.dim() != 3:
        raise ValueError(f'{name} must be a channel-last map [H, W, D], got {tuple(x.shape)}')


#: Extra candidates per keypoint that the bf16 path of :func:`sparse_match` re-scores in fp32.
BF16_RESCORED = 3


def sparse_match(query_desc: Tensor, landmark_desc: Tensor, min_similarity: float = 0.0,
                 ratio: float = 1.0, chunk: int = 256, candidates: int = 1,
                 mutual: bool = False, precision: str = 'auto') -> SparseMatches:
    """
    Cosine top-``candidates`` landmarks for every query descriptor.

    The bf16 path (:func:`liteloc_ros.cpu.use_bf16`) ranks the landmarks with a bfloat16
    product, then re-scores each keypoint's best ``k +`` :data:`BF16_RESCORED` in float32: the
    similarities returned are float32 ones and the ranking differs from float32's only where
    a landmark outside that shortlist comes within bf16 round-off (about 0.004) of it; the
    mutual check uses the bf16 column maxima.

    :param query_desc: L2-normalised query descriptors [K, D]
    :param landmark_desc: L2-normalised landmark descriptors [L, D]
    :param min_similarity: matches below this cosine similarity are dropped
    :param ratio: keep a keypoint's matches only when ``d1 < ratio * d2`` for the L2 distances
        of its best and its second best landmark (1.0 disables the test)
    :param chunk: query rows per block of the similarity matrix (blocks that stay in cache
        were 2.5x faster on CPU than one ``K x L`` product)
    :param candidates: landmarks kept per keypoint, best first: on views far from the mapping
        views the right landmark is often the second or third most similar one
    :param mutual: keep a pair only when the keypoint is also the landmark's most similar
        keypoint
    :param precision: ``'auto'``, ``'fp32'`` or ``'bf16'`` (:func:`liteloc_ros.cpu.use_bf16`)
    :return: the matches, by query index, then by rank
    """
    if query_desc.dim() != 2 or landmark_desc.dim() != 2 or \
            query_desc.shape[1] != landmark_desc.shape[1]:
        raise ValueError(f'descriptor shapes {tuple(query_desc.shape)} and '
                         f'{tuple(landmark_desc.shape)} do not match')
    if candidates < 1:
        raise ValueError(f'candidates must be >= 1, got {candidates}')
    empty = torch.zeros(0, dtype=torch.long, device=query_desc.device)
    if query_desc.shape[0] == 0 or landmark_desc.shape[0] == 0:
        return SparseMatches(empty, empty, torch.zeros(0, device=query_desc.device))
    k = min(max(candidates, 2 if ratio < 1.0 else 1), landmark_desc.shape[0])
    bf16 = use_bf16(precision, query_desc.device)
    lt = landmark_desc.T.contiguous()
    if bf16:
        lt_b, q_b = lt.bfloat16(), query_desc.bfloat16()
        shortlist = min(k + BF16_RESCORED, landmark_desc.shape[0])
    tops, idxs = [], []
    if mutual:      # each landmark's most similar keypoint, kept across the blocks
        col_best = torch.full((landmark_desc.shape[0],), -2.0, device=query_desc.device)
        col_arg = torch.zeros(landmark_desc.shape[0], dtype=torch.long, device=query_desc.device)
    for a in range(0, query_desc.shape[0], chunk):
        if bf16:
            sim = q_b[a:a + chunk] @ lt_b
            i = torch.topk(sim, shortlist, dim=1).indices
            exact = torch.einsum('cd,ckd->ck', query_desc[a:a + chunk], landmark_desc[i])
            t, order = torch.topk(exact, k, dim=1)
            tops.append(t)
            idxs.append(i.gather(1, order))
        else:
            sim = query_desc[a:a + chunk] @ lt
            if k == 1:
                best, arg = sim.max(dim=1)
                tops.append(best[:, None])
                idxs.append(arg[:, None])
            else:
                t, i = torch.topk(sim, k, dim=1)
                tops.append(t)
                idxs.append(i)
        if mutual:
            cb, ca = sim.max(dim=0)
            cb = cb.float()
            better = cb > col_best
            col_best = torch.where(better, cb, col_best)
            col_arg = torch.where(better, ca + a, col_arg)
    top, idx = torch.cat(tops), torch.cat(idxs)
    n_keep = min(candidates, k)
    keep = top[:, :n_keep] >= min_similarity
    if ratio < 1.0 and k >= 2:
        d = torch.sqrt(torch.clamp(2.0 - 2.0 * top, min=0.0))
        keep &= (d[:, 0] < ratio * d[:, 1])[:, None]
    if mutual:
        rows = torch.arange(len(top), device=top.device)[:, None]
        keep &= col_arg[idx[:, :n_keep]] == rows
    q, r = torch.nonzero(keep, as_tuple=True)
    return SparseMatches(q, idx[q, r], top[q, r])


def sample_descriptors(desc: Tensor, uv: Tensor, stride: float) -> Tensor:
    """
    Bilinearly sample a channel-first descriptor map at image pixels and renormalise.

    :param desc: descriptor map ``[D, h, w]`` at ``stride`` pixels per cell
    :param uv: pixel coordinates in the image the map was computed on (+0.5 convention) [K, 2]
    :param stride: image pixels per descriptor cell
    :return: L2-normalised descriptors [K, D]
    """
    D, h, w = desc.shape
    if uv.numel() == 0:
        return desc.new_zeros(0, D)
    # align_corners=False: normalised -1 / +1 are the outer edges of the grid, i.e. pixel 0 and
    # w * stride in the +0.5 convention.
    grid = torch.stack([uv[:, 0] / (w * stride) * 2 - 1, uv[:, 1] / (h * stride) * 2 - 1], -1)
    out = F.grid_sample(desc[None], grid[None, None].to(desc.dtype), mode='bilinear',
                        align_corners=False, padding_mode='border')[0, :, 0]
    return _normalize_last(out.T)


def coarse_match(query: Tensor, rendered: Tensor, rendered_valid: Optional[Tensor] = None,
                 temperature: float = 0.1, min_confidence: float = 0.0,
                 chunk: int = 128, precision: str = 'fp32') -> CoarseMatches:
    """
    Dual-softmax mutual-nearest-neighbour matching of two coarse feature grids.

    The matching probability is ``P = softmax_rows(S / T) * softmax_cols(S / T)`` for the cosine
    correlation ``S`` of every query cell with every valid rendered cell. P is never formed:
    with ``Z_r, Z_c`` the row and column sums of ``exp(S / T)``, the best column of row i
    maximises ``S_ij / T - log(Z_c,j) / 2`` and the best row of column j maximises
    ``S_ij / T - log(Z_r,i) / 2``, i.e. both maximise ``log(P_ij) / 2``, which the second pass
    computes directly as a product with the two log terms appended to the feature vectors;
    the column maximum is checked by value, which avoids slow column-wise ``argmax`` on CPU.
    The correlation is computed in blocks of ``chunk`` rows, twice (once for the sums, once
    for the maxima): a block stays in cache while it is used, whereas the whole ``(h w)^2``
    matrix is memory-bound (writing and reading it cost more than the second product;
    measurements in ``docs/decisions/localization.md``).

    The bf16 path (:func:`liteloc_ros.cpu.use_bf16`) computes both products in bfloat16 with
    float32 accumulation (torch returns them rounded to bf16): the first one as
    ``S / T - 1 / T``, so that the largest scores, which dominate the sums, are the ones
    rounded most finely; the log terms enter the second one split into two bfloat16 parts;
    exponentials and sums are float32, and the confidences of the matches are recomputed in
    float32 (ties that the rounding creates at a column's maximum go to the larger one). The
    matches differ from float32's only at near-ties (tolerance, tested: >= 95 % shared pairs,
    confidences within 3 %). It is opt-in (``precision='auto'`` or ``'bf16'``): it measured
    no faster than float32 (``docs/decisions/localization.md``).

    :param query: query feature grid [h, w, D]
    :param rendered: rendered feature grid of the same size [h, w, D]
    :param rendered_valid: rendered cells that may be matched (e.g. alpha above a floor) [h, w]
    :param temperature: softmax temperature (0.1 in STDLoc; at least 0.0125 so that
        ``exp(S / T)`` stays finite in float32)
    :param min_confidence: pairs with ``P`` below this are dropped
    :param chunk: query rows per block
    :param precision: ``'fp32'``, ``'auto'`` or ``'bf16'`` (:func:`liteloc_ros.cpu.use_bf16`)
    :return: the mutual nearest neighbours, by increasing query index
    """
    _check_map('query', query)
    _check_map('rendered', rendered)
    if query.shape != rendered.shape:
        raise ValueError(f'grids differ: {tuple(query.shape)} vs {tuple(rendered.shape)}')
    if temperature < 0.0125:
        raise ValueError(f'temperature must be at least 0.0125, got {temperature}')
    D = query.shape[-1]
    q = query.reshape(-1, D) * (1.0 / temperature)
    r_all = rendered.reshape(-1, D)
    if rendered_valid is None:
        cols = torch.arange(r_all.shape[0], device=q.device)
    else:
        cols = torch.nonzero(rendered_valid.reshape(-1), as_tuple=False).reshape(-1)
    empty = torch.zeros(0, dtype=torch.long, device=q.device)
    if cols.numel() == 0:
        return CoarseMatches(empty, empty, torch.zeros(0, device=q.device))
    r = r_all[cols].T.contiguous()                             # [D, Nr]
    bf16 = use_bf16(precision, q.device)
    blk_buf = q.new_empty(min(chunk, q.shape[0]), r.shape[1])
    blk_b = blk_buf.bfloat16() if bf16 else None
    # bf16 path: the products give S / T - 1 / T, at most ~0 (an extra dimension), where bf16's
    # rounding is finest for the largest scores, the ones that dominate the sums
    shift = float(torch.tensor(1.0 / temperature).bfloat16()) if bf16 else 0.0   # exact
    half_lr, half_lc = _coarse_log_sums(q, r, shift, chunk, blk_buf, blk_b)
    best_col, best_val, mutual = _coarse_mutual(q, r, half_lr, half_lc, chunk, blk_buf, blk_b)
    qi = torch.nonzero(mutual, as_tuple=False).reshape(-1)
    cj = best_col[qi]
    if bf16:
        qi, cj, conf = _fp32_confidences(q, r, qi, cj, half_lr, half_lc)
    else:
        conf = torch.exp(2.0 * best_val[qi])
    keep = conf >= min_confidence
    return CoarseMatches(qi[keep], cols[cj[keep]], conf[keep])


def _block_product(a: Tensor, b: Tensor, out: Tensor, out_bf16: Optional[Tensor]) -> Tensor:
    """
    Compute ``a @ b`` into ``out``, through its bfloat16 buffer ``out_bf16`` on the bf16 path.

    :param a: rows of the left factor [n, K] (bfloat16 with ``out_bf16``)
    :param b: the right factor [K, m] (bfloat16 with ``out_bf16``)
    :param out: float32 block [n, m]
    :param out_bf16: bfloat16 buffer of at least n rows, or ``None`` (float32 product)
    :return: ``out``
    """
    if out_bf16 is None:
        torch.mm(a, b, out=out)
    else:
        torch.mm(a, b, out=out_bf16[:out.shape[0]])
        out.copy_(out_bf16[:out.shape[0]])
    return out


def _coarse_log_sums(q: Tensor, r: Tensor, shift: float, chunk: int, blk_buf: Tensor,
                     blk_b: Optional[Tensor]) -> Tuple[Tensor, Tensor]:
    """
    First pass of :func:`coarse_match`: halves of the log row and column sums of ``exp(S / T)``.

    :param q: query rows scaled by ``1 / T`` [Nq, D]
    :param r: valid rendered columns [D, Nr]
    :param shift: what the bf16 products leave out of ``S / T`` (0 for float32)
    :param chunk: query rows per block
    :param blk_buf: float32 block buffer [chunk, Nr]
    :param blk_b: its bfloat16 twin (bf16 path) or ``None``
    :return: ``log(Z_r) / 2`` [Nq] and ``log(Z_c) / 2`` [Nr]
    """
    nq, nr = q.shape[0], r.shape[1]
    q_b, r_b = q, r
    if blk_b is not None:
        q_b = torch.cat([q, q.new_full((nq, 1), -shift)], 1).bfloat16()
        r_b = torch.cat([r, r.new_ones(1, nr)], 0).bfloat16()
    z_row = q.new_empty(nq)
    z_col = q.new_zeros(nr)
    for a in range(0, nq, chunk):
        blk = _block_product(q_b[a:a + chunk], r_b, blk_buf[:min(chunk, nq - a)], blk_b)
        blk.exp_()                                             # exp(S / T)
        z_row[a:a + chunk] = blk.sum(1)
        z_col += blk.sum(0)
    return 0.5 * (torch.log(z_row) + shift), 0.5 * (torch.log(z_col) + shift)


def _coarse_mutual(q: Tensor, r: Tensor, half_lr: Tensor, half_lc: Tensor, chunk: int,
                   blk_buf: Tensor, blk_b: Optional[Tensor]) -> Tuple[Tensor, Tensor, Tensor]:
    """
    Second pass of :func:`coarse_match`: each row's best column and the mutual test.

    The product, with the two log terms folded in as extra dimensions, is
    ``B = S/T - lr/2 - lc/2 = log(P) / 2``: its row argmax and column max are the MNN test.

    :param q: query rows scaled by ``1 / T`` [Nq, D]
    :param r: valid rendered columns [D, Nr]
    :param half_lr: ``log(Z_r) / 2`` [Nq]
    :param half_lc: ``log(Z_c) / 2`` [Nr]
    :param chunk: query rows per block
    :param blk_buf: float32 block buffer [chunk, Nr]
    :param blk_b: its bfloat16 twin (bf16 path) or ``None``
    :return: best column of each row [Nq], its value of ``B`` [Nq], whether it is its
        column's maximum too [Nq]
    """
    nq, nr = q.shape[0], r.shape[1]
    if blk_b is not None:        # each log term as a bf16 pair hi + lo
        lr_hi, lc_hi = half_lr.bfloat16().float(), half_lc.bfloat16().float()
        lr_terms = torch.stack([lr_hi, half_lr - lr_hi], 1)
        lc_terms = torch.stack([lc_hi, half_lc - lc_hi], 0)
    else:
        lr_terms, lc_terms = half_lr[:, None], half_lc[None]
    qa = torch.cat([q, -lr_terms, q.new_ones(nq, lc_terms.shape[0])], 1)
    ra = torch.cat([r, r.new_ones(lr_terms.shape[1], nr), -lc_terms], 0).contiguous()
    if blk_b is not None:
        qa, ra = qa.bfloat16(), ra.bfloat16()
    col_max = torch.full_like(half_lc, -float('inf'))
    best_col, best_val = [], []
    for a in range(0, nq, chunk):
        blk = _block_product(qa[a:a + chunk], ra, blk_buf[:min(chunk, nq - a)], blk_b)
        val, idx = torch.max(blk, dim=1)                       # best column of each row
        best_col.append(idx)
        best_val.append(val)
        torch.maximum(col_max, torch.amax(blk, dim=0), out=col_max)
    best_col = torch.cat(best_col)
    best_val = torch.cat(best_val)
    return best_col, best_val, best_val >= col_max[best_col]


def _fp32_confidences(q: Tensor, r: Tensor, qi: Tensor, cj: Tensor, half_lr: Tensor,
                      half_lc: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """
    Confidences of the bf16 path's mutual pairs, recomputed in float32 (:func:`coarse_match`).

    ``log P = 2 S / T - log Z_r - log Z_c``; where bf16 rounding ties rows at a column's
    maximum, the float32 confidence decides (the larger one stays).

    :param q: query rows scaled by ``1 / T`` [Nq, D]
    :param r: valid rendered columns [D, Nr]
    :param qi: query rows of the pairs [M]
    :param cj: their columns [M]
    :param half_lr: ``log(Z_r) / 2`` [Nq]
    :param half_lc: ``log(Z_c) / 2`` [Nr]
    :return: the rows, columns and confidences of the pairs kept
    """
    s = torch.einsum('md,dm->m', q[qi], r[:, cj])
    conf = torch.exp(2.0 * (s - half_lr[qi] - half_lc[cj]))
    top = torch.full_like(half_lc, -1.0).scatter_reduce(0, cj, conf, 'amax')
    one = conf >= top[cj]
    return qi[one], cj[one], conf[one]


def _shift_grid(x: Tensor, dy: int, dx: int, fill: float) -> Tensor:
    """``out[..., i, j] = x[..., i + dy, j + dx]``, ``fill`` where that falls outside."""
    h, w = x.shape[-2:]
    out = torch.full_like(x, fill)
    out[..., max(-dy, 0):h - max(dy, 0), max(-dx, 0):w - max(dx, 0)] = \
        x[..., max(dy, 0):h + min(dy, 0), max(dx, 0):w + min(dx, 0)]
    return out


def coarse_match_local(query: Tensor, rendered: Tensor, rendered_valid: Optional[Tensor] = None,
                       radius: int = 2, temperature: float = 0.1,
                       min_confidence: float = 0.0,
                       offset: Tuple[int, int] = (0, 0)) -> CoarseMatches:
    """
    Dual-softmax MNN restricted to rendered cells within ``radius`` cells of the query cell.

    For a rendered view already close to the query pose (a later dense iteration, or tracking
    from a predicted pose) the true match lies within a few cells, and the all-vs-all
    correlation of :func:`coarse_match` (``(h w)^2`` entries) shrinks to ``h w (2 r + 1)^2``.
    Both softmaxes run over the local neighbourhoods (a query cell's candidates, and the query
    cells that see a rendered cell), so the probabilities are larger than the all-vs-all ones
    for the same features. On CPU a compiled kernel computes it (numba, when installed), else
    torch; both give the same matches up to float round-off at near-ties.

    :param query: query feature grid [h, w, D]
    :param rendered: rendered feature grid of the same size [h, w, D]
    :param rendered_valid: rendered cells that may be matched [h, w]
    :param radius: search radius in cells
    :param temperature: softmax temperature
    :param min_confidence: pairs with a lower probability are dropped
    :param offset: ``(dy, dx)`` cells: the window of query cell ``(i, j)`` is centred on
        rendered cell ``(i + dy, j + dx)`` (a rendered view whose content is shifted by a
        known amount, e.g. a render at a previous pose)
    :return: the mutual nearest neighbours, by increasing query index
    """
    _check_map('query', query)
    _check_map('rendered', rendered)
    if query.shape != rendered.shape:
        raise ValueError(f'grids differ: {tuple(query.shape)} vs {tuple(rendered.shape)}')
    if temperature <= 0 or radius < 0:
        raise ValueError(f'invalid temperature {temperature} or radius {radius}')
    h, w, _ = query.shape
    dy, dx = (int(v) for v in offset)
    if dy or dx:
        # match against the rendered grid moved by -offset, then move the indices back
        valid = torch.ones(h, w, dtype=torch.bool, device=query.device) \
            if rendered_valid is None else rendered_valid.bool()
        m = coarse_match_local(query, _shift_grid(rendered.permute(2, 0, 1), dy, dx,
                                                  0.0).permute(1, 2, 0).contiguous(),
                               _shift_grid(valid, dy, dx, False), radius, temperature,
                               min_confidence)
        return CoarseMatches(m.query_idx, m.rendered_idx + dy * w + dx, m.confidence)
    if _kernels is not None and query.device.type == 'cpu':
        return _coarse_match_local_numba(query, rendered, rendered_valid, int(radius),
                                         temperature, min_confidence)
    return _coarse_match_local_torch(query, rendered, rendered_valid, int(radius),
                                     temperature, min_confidence)


def _np32(x: Tensor) -> np.ndarray:
    """Contiguous float32 numpy view (or copy) of a CPU tensor."""
    return x.detach().to(torch.float32).contiguous().numpy()


def _coarse_match_local_numba(query: Tensor, rendered: Tensor, rendered_valid: Optional[Tensor],
                              radius: int, temperature: float,
                              min_confidence: float) -> CoarseMatches:
    """:func:`coarse_match_local` with the compiled kernels of :mod:`._kernels`."""
    h, w, D = query.shape
    n = 2 * radius + 1
    valid = np.ones(h * w, dtype=np.bool_) if rendered_valid is None else \
        rendered_valid.reshape(-1).bool().contiguous().numpy()
    s = np.empty((n * n, h * w), dtype=np.float32)
    _kernels.local_scores(_np32(query).reshape(-1, D), _np32(rendered).reshape(-1, D), valid,
                          h, w, radius, np.float32(temperature), s)
    out_r = np.zeros(h * w, dtype=np.int64)
    out_conf = np.zeros(h * w, dtype=np.float64)
    keep = np.zeros(h * w, dtype=np.bool_)
    _kernels.local_mnn(s, h, w, radius, float(min_confidence), out_r, out_conf, keep)
    qi = np.flatnonzero(keep)
    dev = query.device
    return CoarseMatches(torch.from_numpy(qi).to(dev), torch.from_numpy(out_r[qi]).to(dev),
                         torch.from_numpy(out_conf[qi].astype(np.float32)).to(dev))


def _coarse_match_local_torch(query: Tensor, rendered: Tensor, rendered_valid: Optional[Tensor],
                              radius: int, temperature: float,
                              min_confidence: float) -> CoarseMatches:
    """:func:`coarse_match_local` in torch (any device; the reference of the kernels)."""
    h, w, _ = query.shape
    ninf = -float('inf')
    valid = torch.ones(h, w, dtype=torch.bool, device=query.device) \
        if rendered_valid is None else rendered_valid.bool()
    offsets = [(dy, dx) for dy in range(-radius, radius + 1) for dx in range(-radius, radius + 1)]
    r_hw = rendered.permute(2, 0, 1)
    q_hw = query.permute(2, 0, 1)
    # s[k, i, j]: query (i, j) against rendered (i + dy_k, j + dx_k)
    s = torch.stack([
        ((q_hw * _shift_grid(r_hw, dy, dx, 0.0)).sum(0) / temperature).masked_fill(
            ~_shift_grid(valid, dy, dx, False), ninf) for dy, dx in offsets])
    lr = torch.logsumexp(s, dim=0)                                   # [h, w] per query cell
    # column view: c[k, i, j] = s[k] at the query cell that sees rendered (i, j) via offset k
    c = torch.stack([_shift_grid(s[k], -dy, -dx, ninf) for k, (dy, dx) in enumerate(offsets)])
    lc = torch.logsumexp(c, dim=0)                                   # [h, w] per rendered cell
    lc_at = torch.stack([_shift_grid(lc, dy, dx, ninf) for dy, dx in offsets])
    logp = 2 * s - lr[None] - lc_at                                  # [K, h, w]
    logp = torch.nan_to_num(logp, nan=ninf)
    best_k = logp.argmax(0)                                          # per query cell
    lr_at = torch.stack([_shift_grid(lr, -dy, -dx, ninf) for dy, dx in offsets])
    logp_c = torch.nan_to_num(2 * c - lr_at - lc[None], nan=ninf)
    best_kc = logp_c.argmax(0)                                       # per rendered cell
    off = torch.tensor(offsets, device=query.device)
    ii, jj = torch.meshgrid(torch.arange(h, device=query.device),
                            torch.arange(w, device=query.device), indexing='ij')
    ri = ii + off[best_k, 0]
    rj = jj + off[best_k, 1]
    conf = torch.exp(logp.gather(0, best_k[None])[0])
    inside = (ri >= 0) & (ri < h) & (rj >= 0) & (rj < w) & torch.isfinite(
        logp.gather(0, best_k[None])[0])
    ric, rjc = ri.clamp(0, h - 1), rj.clamp(0, w - 1)
    mutual = inside & (best_kc[ric, rjc] == best_k) & (conf >= min_confidence)
    qi = torch.nonzero(mutual.reshape(-1), as_tuple=False).reshape(-1)
    rflat = (ric * w + rjc).reshape(-1)
    return CoarseMatches(qi, rflat[qi], conf.reshape(-1)[qi])


def _normalize_last(x: Tensor) -> Tensor:
    """L2-normalise along the last dimension (zero vectors stay zero)."""
    return x / torch.linalg.vector_norm(x, dim=-1, keepdim=True).clamp_min(1e-12)


def upsample_map(grid: Tensor, height: int, width: int) -> Tensor:
    """
    Bilinearly resize a channel-last feature map and renormalise it (STDLoc's fine map).

    :param grid: feature map [h, w, D]
    :param height: output height H
    :param width: output width W
    :return: L2-normalised contiguous map [H, W, D]
    """
    _check_map('grid', grid)
    if tuple(grid.shape[:2]) == (height, width):
        return grid
    # Resizing a contiguous NCHW tensor and permuting once was 2-3x faster on CPU than
    # resizing the channel-last view.
    x = F.interpolate(grid.permute(2, 0, 1)[None].contiguous(), size=(height, width),
                      mode='bilinear', align_corners=False)[0]
    return _normalize_last(x.permute(1, 2, 0).contiguous())


def downsample_map(fine: Tensor, height: int, width: int) -> Tensor:
    """
    Area-average a channel-last feature map to a coarser grid and renormalise it.

    :param fine: feature map [H, W, D]
    :param height: output height h
    :param width: output width w
    :return: L2-normalised map [h, w, D] (zero where the input is zero)
    """
    _check_map('fine', fine)
    H, W, D = fine.shape
    if (H, W) == (height, width):
        return fine
    if H % height == 0 and W % width == 0:
        # block sums, rows then columns (the normalisation makes sums and means the same);
        # 10x faster on CPU than one mean over the two block axes
        x = fine.reshape(height, H // height, W, D).sum(1)
        x = x.reshape(height, width, W // width, D).sum(2)
    else:
        x = F.adaptive_avg_pool2d(fine.permute(2, 0, 1)[None].contiguous(),
                                  (height, width))[0].permute(1, 2, 0)
    return _normalize_last(x)


def _window_pixels(cells: Tensor, w: int, s: int, h: Optional[int] = None,
                   border: int = 0) -> Tensor:
    """
    Flat fine-map pixel indices ``[M, (s + 2 b)^2]`` of the windows under coarse cells.

    With ``border`` b the window grows by b pixels on every side, clamped to the map of
    ``h x w`` cells (``h`` needed then).
    """
    ci = torch.div(cells, w, rounding_mode='floor')
    cj = cells - ci * w
    off = torch.arange(-border, s + border, device=cells.device)
    rows = ci[:, None] * s + off[None]                          # [M, s + 2b]
    cols = cj[:, None] * s + off[None]
    if border:
        rows = rows.clamp(0, h * s - 1)
        cols = cols.clamp(0, w * s - 1)
    n = s + 2 * border
    return (rows[:, :, None] * (w * s) + cols[:, None, :]).reshape(cells.shape[0], n * n)


def fine_match(query_fine: Tensor, rendered_fine: Tensor, coarse: CoarseMatches,
               window: int = 8, temperature: float = 0.1, min_confidence: float = 0.0,
               rendered_valid: Optional[Tensor] = None, subpixel: bool = True,
               chunk: int = 1024) -> DenseMatches:
    """
    Window-level dual-softmax + MNN under each coarse match (STDLoc), optionally sub-pixel.

    STDLoc keeps integer pixels. With ``subpixel`` the rendered side of every match moves to the
    peak of a parabola fitted, along each axis, to the query feature's cosine similarity with
    the matched rendered pixel and its two neighbours (offset clamped to half a pixel; none
    where the three values show no peak). This recovers accuracy when the fine level is
    rendered below full resolution.

    :param query_fine: full-resolution query map [H, W, D] (H = h * window)
    :param rendered_fine: full-resolution rendered map [H, W, D]
    :param coarse: matches between the coarse grids ``[H / window, W / window]``
    :param window: pixels per coarse cell along each axis
    :param temperature: softmax temperature
    :param min_confidence: fine pairs below this probability are dropped
    :param rendered_valid: full-resolution pixels that may be matched [H, W]
    :param subpixel: refine the rendered-side positions to sub-pixel precision
    :param chunk: coarse matches processed at once (bounds the memory)
    :return: dense matches with pixel-centre coordinates in the full-resolution image
    """
    _check_map('query_fine', query_fine)
    _check_map('rendered_fine', rendered_fine)
    if query_fine.shape != rendered_fine.shape:
        raise ValueError(f'fine maps differ: {tuple(query_fine.shape)} vs '
                         f'{tuple(rendered_fine.shape)}')
    H, W, D = query_fine.shape
    s = int(window)
    if s <= 0 or H % s or W % s:
        raise ValueError(f'window {window} does not divide the fine map {H}x{W}')
    if _kernels is not None and query_fine.device.type == 'cpu':
        return _fine_match_numba(query_fine, rendered_fine, coarse, s, temperature,
                                 min_confidence, rendered_valid, subpixel)
    return _fine_match_torch(query_fine, rendered_fine, coarse, s, temperature, min_confidence,
                             rendered_valid, subpixel, chunk)


def _pixels_to_uv(pix: Tensor, W: int) -> Tensor:
    """Pixel-centre coordinates ``[M, 2]`` of flat pixel indices of a map ``W`` wide."""
    r = torch.div(pix, W, rounding_mode='floor')
    return torch.stack([(pix - r * W).float() + 0.5, r.float() + 0.5], dim=1)


def _fine_match_numba(query_fine: Tensor, rendered_fine: Tensor, coarse: CoarseMatches, s: int,
                      temperature: float, min_confidence: float,
                      rendered_valid: Optional[Tensor], subpixel: bool) -> DenseMatches:
    """:func:`fine_match` with the compiled kernel of :mod:`._kernels`."""
    H, W, D = query_fine.shape
    m = len(coarse)
    rv = np.ones(H * W, dtype=np.bool_) if rendered_valid is None else \
        rendered_valid.reshape(-1).bool().contiguous().numpy()
    keep = np.zeros((m, s * s), dtype=np.bool_)
    rpix = np.zeros((m, s * s), dtype=np.int64)
    conf = np.zeros((m, s * s), dtype=np.float64)
    off = np.zeros((m, s * s, 2), dtype=np.float32)
    _kernels.fine_windows(_np32(query_fine).reshape(-1, D), _np32(rendered_fine).reshape(-1, D),
                          rv, coarse.query_idx.cpu().numpy().astype(np.int64),
                          coarse.rendered_idx.cpu().numpy().astype(np.int64), W // s, s,
                          1 if subpixel else 0, np.float32(1.0 / temperature),
                          float(min_confidence), bool(subpixel), keep, rpix, conf, off)
    mi, a = np.nonzero(keep)
    w = W // s
    qc = coarse.query_idx.cpu().numpy()[mi]
    qpix = ((qc // w) * s + a // s) * W + (qc % w) * s + a % s
    dev = query_fine.device
    r_uv = _pixels_to_uv(torch.from_numpy(rpix[mi, a]), W) + torch.from_numpy(off[mi, a])
    return DenseMatches(_pixels_to_uv(torch.from_numpy(qpix), W).to(dev), r_uv.to(dev),
                        torch.from_numpy(conf[mi, a].astype(np.float32)).to(dev))


def _fine_match_torch(query_fine: Tensor, rendered_fine: Tensor, coarse: CoarseMatches, s: int,
                      temperature: float, min_confidence: float,
                      rendered_valid: Optional[Tensor], subpixel: bool,
                      chunk: int) -> DenseMatches:
    """:func:`fine_match` in torch (any device; the reference of the kernel)."""
    H, W, D = query_fine.shape
    w = W // s
    qf = query_fine.reshape(-1, D)
    rf = rendered_fine.reshape(-1, D)
    rv = None if rendered_valid is None else rendered_valid.reshape(-1)
    h = H // s
    b = 1 if subpixel else 0
    n = s + 2 * b
    # window position (dy, dx) -> index in the bordered window
    core = ((torch.arange(s)[:, None] + b) * n + torch.arange(s)[None] + b).reshape(-1)
    core = core.to(qf.device)
    out_q, out_r, out_c, out_off = [], [], [], []
    for a in range(0, len(coarse), chunk):
        qpix = _window_pixels(coarse.query_idx[a:a + chunk], w, s)              # [M, S]
        rext = _window_pixels(coarse.rendered_idx[a:a + chunk], w, s, h, b)     # [M, E]
        sim = torch.bmm(qf[qpix], rf[rext].transpose(1, 2))                    # [M, S, E]
        rpix = rext[:, core]
        corr = sim[:, :, core] * (1.0 / temperature)
        if rv is not None:
            corr = corr.masked_fill(~rv[rpix][:, None, :], float('-inf'))
        p = F.softmax(corr, dim=1) * F.softmax(corr, dim=2)
        p = torch.nan_to_num(p, nan=0.0)
        best_c = p.argmax(dim=2, keepdim=True)                  # [M, S, 1]
        best_r = p.argmax(dim=1, keepdim=True)                  # [M, 1, S]
        pmax = p.gather(2, best_c)[..., 0]                      # [M, S]
        mutual = best_r[:, 0].gather(1, best_c[..., 0]) == torch.arange(
            s * s, device=p.device)[None]
        keep = mutual & (pmax > 0) & (pmax >= min_confidence)
        m, i = torch.nonzero(keep, as_tuple=True)
        j = best_c[m, i, 0]
        out_q.append(qpix[m, i])
        out_r.append(rpix[m, j])
        out_c.append(pmax[m, i])
        if subpixel:
            out_off.append(_subpixel_offsets(sim[m, i], rext[m], core[j], n))
    if not out_q:
        z = query_fine.new_zeros(0, 2)
        return DenseMatches(z, z.clone(), query_fine.new_zeros(0))
    qpix, rpix = torch.cat(out_q), torch.cat(out_r)
    r_uv = _pixels_to_uv(rpix, W)
    if subpixel:
        r_uv = r_uv + torch.cat(out_off)
    return DenseMatches(_pixels_to_uv(qpix, W), r_uv, torch.cat(out_c))


def _subpixel_offsets(sim: Tensor, pix: Tensor, e: Tensor, n: int) -> Tensor:
    """
    Parabola-peak ``(du, dv)`` [K, 2] around entry ``e`` of bordered ``n x n`` windows.

    :param sim: similarities of each match's query pixel with its bordered window [K, n * n]
    :param pix: fine-map pixel index of every window entry [K, n * n]
    :param e: window entry of each match [K]
    :param n: bordered window side
    :return: offsets in ``[-0.5, 0.5]``; 0 along an axis where a neighbour is clamped at the
        map edge (it repeats the centre pixel) or the three values show no peak
    """
    def at(k: Tensor, x: Tensor) -> Tensor:
        return x.gather(1, k[:, None])[:, 0]

    s0, p0 = at(e, sim), at(e, pix)
    out = []
    for step in (1, n):
        lo, hi = e - step, e + step
        sm, sp = at(lo, sim), at(hi, sim)
        curv = sm - 2 * s0 + sp
        ok = (curv < 0) & (at(lo, pix) != p0) & (at(hi, pix) != p0)
        off = torch.where(ok, 0.5 * (sm - sp) / curv.clamp(max=-1e-12), torch.zeros_like(curv))
        out.append(off.clamp(-0.5, 0.5))
    return torch.stack(out, dim=1)


def bilinear_depth(depth: np.ndarray, uv: np.ndarray,
                   max_rel_spread: float = 0.1) -> Tuple[np.ndarray, np.ndarray]:
    """
    Bilinear depth at pixel coordinates, refusing samples that straddle a depth edge.

    :param depth: depth map (0 = invalid) [h, w]
    :param uv: pixel coordinates in this map's pixels (+0.5 convention) [N, 2]
    :param max_rel_spread: a sample is invalid when its four neighbours' depths spread by more
        than this fraction of their mean (interpolating across an occlusion edge invents a
        surface), or when any of them is invalid
    :return: ``(depth [N], valid [N])``
    """
    h, w = depth.shape
    x = uv[:, 0] - 0.5
    y = uv[:, 1] - 0.5
    x0 = np.clip(np.floor(x).astype(np.int64), 0, w - 1)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, h - 1)
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    fx = np.clip(x - x0, 0.0, 1.0)
    fy = np.clip(y - y0, 0.0, 1.0)
    d00, d01 = depth[y0, x0], depth[y0, x1]
    d10, d11 = depth[y1, x0], depth[y1, x1]
    stack = np.stack([d00, d01, d10, d11], 1)
    dmin, dmax = stack.min(1), stack.max(1)
    z = (d00 * (1 - fx) * (1 - fy) + d01 * fx * (1 - fy) + d10 * (1 - fx) * fy
         + d11 * fx * fy)
    valid = (dmin > 0) & np.isfinite(z) & (dmax - dmin <= max_rel_spread * stack.mean(1))
    return z, valid


def lift_to_world(rendered_uv: np.ndarray, depth: np.ndarray, camera: Camera,
                  T_cw: np.ndarray, max_rel_spread: float = 0.1,
                  ) -> Tuple[np.ndarray, np.ndarray]:
    """
    World points of rendered-view pixels from the rendered depth.

    :param rendered_uv: pixels of the full-resolution rendered view [N, 2]
    :param depth: rendered depth, possibly at a lower resolution than ``camera`` [h, w]
    :param camera: pinhole camera of the full-resolution rendered view
    :param T_cw: world-to-camera pose the view was rendered at (4x4)
    :param max_rel_spread: see :func:`bilinear_depth`
    :return: ``(points [N, 3] world frame, valid [N])``
    """
    h, w = depth.shape
    scale = np.array([w / camera.width, h / camera.height])
    z, valid = bilinear_depth(depth, rendered_uv * scale, max_rel_spread)
    X_c = camera.unproject(rendered_uv, np.where(valid, z, 0.0))
    T_wc = invert_pose(T_cw)
    X_w = X_c @ T_wc[:3, :3].T + T_wc[:3, 3]
    return X_w, valid
