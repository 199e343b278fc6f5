# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
PNG plots of an evaluation: cumulative error distributions and a top view of the trajectory.

Matplotlib runs with the non-interactive Agg backend (no display needed); figures are closed
after saving.
"""

from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np

PathLike = Union[str, Path]


def _pyplot():
    # matplotlib is optional and slow to import: only plotting loads it, headless (Agg)
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path: Path) -> Path:
    """Lay out, write ``fig`` as PNG at ``path`` (creating its folder) and close it."""
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    _pyplot().close(fig)
    return path


#: Error thresholds (cm for translation, degrees for rotation) marked on the CDF: the recalls
#: that ``liteloc-eval`` reports.
THRESHOLDS = (2.0, 5.0, 10.0)


def error_cdf(t_err_cm: Sequence[float], r_err_deg: Sequence[float], path: PathLike,
              title: str = '') -> Path:
    """
    Cumulative distribution of translation and rotation errors, on linear axes from 0.

    Failed queries (infinite errors) never reach the curve's top, so the plateau reads as
    the success rate. Vertical lines mark :data:`THRESHOLDS`; the x axis ends past the 95th
    percentile of the finite errors (at least past the last threshold), and the legend says
    how many finite errors lie beyond it.

    :param t_err_cm: translation errors (cm), ``inf`` for failures [N]
    :param r_err_deg: rotation errors (degrees), ``inf`` for failures [N]
    :param path: PNG file to write
    :param title: figure title
    :return: ``path``
    """
    plt = _pyplot()
    path = Path(path)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, err, label, unit in ((axes[0], t_err_cm, 'translation error (cm)', 'cm'),
                                 (axes[1], r_err_deg, 'rotation error (deg)', 'deg')):
        e = np.asarray(err, dtype=np.float64)
        n = max(e.size, 1)
        fin = np.sort(e[np.isfinite(e)])
        right = THRESHOLDS[-1] * 1.2
        if fin.size:
            right = max(right, 1.1 * float(np.percentile(fin, 95)))
            beyond = int(np.sum(fin > right))
            ax.step(np.concatenate([[0.0], fin]), np.arange(fin.size + 1) / n * 100.0,
                    where='post', label=f'{fin.size} of {e.size} localized'
                    + (f', {beyond} beyond {right:.3g} {unit}' if beyond else ''))
        for x in THRESHOLDS:
            ax.axvline(x, color='grey', lw=0.8, ls='--')
            ax.text(x, 1.0, f' {x:g}', color='grey', fontsize=8, va='bottom')
        ax.set_xlim(0, right)
        ax.set_ylim(0, 100)
        ax.set_xlabel(label)
        ax.set_ylabel('queries (%)')
        ax.grid(True, alpha=0.3)
        if fin.size:
            ax.legend(loc='lower right')
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def trajectory_top_view(gt_centres: np.ndarray, est_centres: np.ndarray, path: PathLike,
                        success: Optional[Sequence[bool]] = None, title: str = '',
                        errors_cm: Optional[Sequence[float]] = None) -> Path:
    """
    Camera centres seen from above, ground truth against estimates, beside error over time.

    "Above" is the plane of the two main directions of the ground-truth centres (their PCA),
    which needs no knowledge of the dataset's up axis. Estimates are coloured by their
    error; a second panel plots the error against the query index, failures marked.

    :param gt_centres: ground-truth camera centres (world frame) [N, 3]
    :param est_centres: estimated camera centres, any value where failed [N, 3]
    :param path: PNG file to write
    :param success: which estimates exist [N] (all when None)
    :param title: figure title (name the map and the queries)
    :param errors_cm: translation error per query [N] (default: the distance between the
        centres)
    :return: ``path``
    """
    plt = _pyplot()
    path = Path(path)
    gt = np.asarray(gt_centres, dtype=np.float64).reshape(-1, 3)
    est = np.asarray(est_centres, dtype=np.float64).reshape(-1, 3)
    ok = np.ones(len(gt), dtype=bool) if success is None else np.asarray(success, dtype=bool)
    ok &= np.all(np.isfinite(est), axis=1)
    err = (np.linalg.norm(est - gt, axis=1) * 100.0 if errors_cm is None
           else np.asarray(errors_cm, dtype=np.float64).reshape(-1))
    mean = gt.mean(axis=0) if len(gt) else np.zeros(3)
    if len(gt) >= 2:
        _, _, vt = np.linalg.svd(gt - mean, full_matrices=False)
        axes2 = vt[:2].T if vt.shape[0] >= 2 else np.eye(3)[:, :2]
    else:
        axes2 = np.eye(3)[:, :2]
    g2 = (gt - mean) @ axes2
    e2 = (est - mean) @ axes2
    fig, (ax, ax_t) = plt.subplots(1, 2, figsize=(12, 5.5),
                                   gridspec_kw={'width_ratios': [1.2, 1]})
    ax.plot(g2[:, 0], g2[:, 1], '-o', ms=3, lw=1, color='tab:green', label='ground truth')
    if ok.any():
        for a, b in zip(g2[ok], e2[ok]):
            ax.plot([a[0], b[0]], [a[1], b[1]], '-', lw=0.5, color='grey')
        sc = ax.scatter(e2[ok, 0], e2[ok, 1], c=err[ok], cmap='viridis_r', marker='x',
                        s=30, vmin=0.0, vmax=max(float(np.max(err[ok])), THRESHOLDS[-1]),
                        label='estimate')
        fig.colorbar(sc, ax=ax, label='translation error (cm)', shrink=0.8)
    if (~ok).any():
        ax.plot(g2[~ok, 0], g2[~ok, 1], 's', ms=6, mfc='none', color='black', label='failed')
    ax.set_aspect('equal', adjustable='datalim')
    ax.set_xlabel('main axis 1 (m)')
    ax.set_ylabel('main axis 2 (m)')
    ax.legend(loc='best')
    ax.grid(True, alpha=0.3)
    idx = np.arange(len(gt))
    ax_t.plot(idx[ok], err[ok], '.-', color='tab:blue', label='translation error')
    if (~ok).any():
        ax_t.plot(idx[~ok], np.zeros(int((~ok).sum())), 'x', color='black', label='failed')
    for x in THRESHOLDS:
        ax_t.axhline(x, color='grey', lw=0.8, ls='--')
    ax_t.set_ylim(bottom=0)
    ax_t.set_xlabel('query (in order)')
    ax_t.set_ylabel('translation error (cm)')
    ax_t.legend(loc='upper right')
    ax_t.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title)
    return _save(fig, path)
