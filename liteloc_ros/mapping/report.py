# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The map report: a top view and a summary of one map file, written beside it.

``liteloc-map`` writes it after every map (posed dataset, rosbag, photos or video alike) and
``liteloc-map --report MAP`` draws it for a map that exists: it reads nothing but the map file
(:class:`liteloc_ros.mapfile.LiteLocMap`), so a map built before the report existed gets one
too, with what its file holds. Three files, named after the map (``scene.liteloc`` ->
``scene_report.*``):

- ``.png``: two top views (looking down the world's up axis, :func:`up_axis`). Left: the
  Gaussians (grey), the landmarks (red), the mapping cameras and their viewing directions
  (blue arrows), over floor cells shaded by the distance to the nearest mapping camera.
  Right: the same cameras over the fraction of viewing directions (headings) that some mapping
  view within ``near_m`` looks along (within ``angle_deg``): the dark cells of either panel are
  the places a query will be far, in position or in direction, from every mapping view.
- ``.json``: the summary (:func:`summarize`): frames kept and dropped and why, Gaussians,
  landmarks, training fit per view, file size, seconds per mapping phase, coverage figures.
- ``.md``: the same summary for a person (:func:`to_markdown`).

Fields a map does not hold (an older map without its cameras, a training run from before the
fit per view was recorded) are ``null`` in the JSON and said so in the markdown.
"""

import argparse
from dataclasses import asdict, dataclass
import json
import logging
import math
from pathlib import Path
import sys
from typing import Any, Dict, List, Optional, Tuple, Union

import numpy as np

from .. import mapfile

logger = logging.getLogger(__name__)

PathLike = Union[str, Path]
#: Suffixes of the three report files, after the map's stem.
SUFFIXES = {'png': '_report.png', 'json': '_report.json', 'md': '_report.md'}
_AXES = 'xyz'


@dataclass(frozen=True)
class ReportConf:
    """
    Settings of the map report.

    :param cells: floor cells along the longer side of the top view
    :param near_m: a mapping view covers the headings of the cells within this horizontal
        distance (0: a tenth of the diagonal of the map's horizontal extent)
    :param angle_deg: a mapping view covers the headings within this angle of its own
    :param headings: headings tested per cell (evenly spaced over 360 degrees)
    :param max_points: Gaussians drawn at most (a seeded subsample beyond)
    :param max_arrows: viewing directions drawn at most (evenly spaced along the views)
    :param worst_views: views named in the summary as the worst fitted
    :param dpi: resolution of the PNG
    """

    cells: int = 60
    near_m: float = 0.0
    angle_deg: float = 30.0
    headings: int = 36
    max_points: int = 20000
    max_arrows: int = 300
    worst_views: int = 5
    dpi: int = 90

    def __post_init__(self):
        if min(self.cells - 1, self.headings, self.max_points, self.max_arrows, self.dpi - 9) < 1:
            raise ValueError(f'bad report settings: {self}')
        if self.near_m < 0 or not 0 < self.angle_deg <= 180:
            raise ValueError(f'near_m must be >= 0 and angle_deg in (0, 180]: {self}')


def report_paths(map_path: PathLike, out_dir: Optional[PathLike] = None) -> Dict[str, Path]:
    """
    Return the report's files of a map: ``{'png', 'json', 'md'}``.

    :param map_path: the map file
    :param out_dir: their folder (default: the map's)
    """
    map_path = Path(map_path)
    folder = Path(out_dir) if out_dir is not None else map_path.parent
    return {k: folder / (map_path.stem + s) for k, s in SUFFIXES.items()}


def up_axis(T_cw: np.ndarray) -> Tuple[int, int]:
    """
    Return the world axis the mapping cameras hold up, and its sign.

    The cameras' mean up vector (OpenCV: minus their y axis) picks the world axis nearest
    to it; without cameras, +z (the ROS and synthetic convention).

    :param T_cw: world-to-camera poses ``[V, 4, 4]`` (V may be 0)
    :return: ``(axis, sign)``, e.g. ``(2, 1)`` for +z
    """
    if len(T_cw) == 0:
        return 2, 1
    up = -np.asarray(T_cw)[:, 1, :3].mean(axis=0)
    k = int(np.argmax(np.abs(up)))
    return k, 1 if up[k] >= 0 else -1


def plane_axes(axis: int, sign: int) -> Tuple[int, int]:
    """World axes ``(a, b)`` of a top view down ``sign`` x ``axis``: ``e_a x e_b`` is up."""
    a, b = (axis + 1) % 3, (axis + 2) % 3
    return (a, b) if sign > 0 else (b, a)


def _cameras(m: mapfile.LiteLocMap, ab: Tuple[int, int]) -> Tuple[np.ndarray, np.ndarray]:
    """Camera centres ``[V, 2]`` and unit horizontal viewing directions ``[V, 2]`` (0: none)."""
    if not m.views:
        return np.zeros((0, 2)), np.zeros((0, 2))
    T = m.views['T_cw'].numpy()
    R, t = T[:, :3, :3], T[:, :3, 3]
    centres = -np.einsum('vji,vj->vi', R, t)
    forward = R[:, 2, :]
    f = forward[:, list(ab)]
    n = np.linalg.norm(f, axis=1, keepdims=True)
    f = np.where(n > 0.2, f / np.maximum(n, 1e-12), 0.0)
    return centres[:, list(ab)], f


def coverage_grid(means2: np.ndarray, cams: np.ndarray, dirs: np.ndarray,
                  conf: ReportConf) -> Dict[str, Any]:
    """
    Shade the floor: per cell, the distance to the nearest camera and the headings covered.

    :param means2: Gaussian means in the top view ``[N, 2]`` (the floor is their 1st to 99th
        percentile box, with the cameras, plus a margin)
    :param cams: camera centres ``[V, 2]``; ``dirs``: their unit headings ``[V, 2]`` (zero
        for a camera looking straight up or down)
    :param conf: settings
    :return: ``{'extent': [x0, x1, y0, y1], 'cell_m', 'near_m', 'distance': [H, W] metres
        (None without cameras), 'heading': [H, W] fraction of headings covered}``
    """
    pts = means2 if len(means2) else np.zeros((1, 2))
    lo, hi = np.percentile(pts, 1, axis=0), np.percentile(pts, 99, axis=0)
    if len(cams):
        lo, hi = np.minimum(lo, cams.min(0)), np.maximum(hi, cams.max(0))
    span = np.maximum(hi - lo, 1e-3)
    lo, hi = lo - 0.05 * span, hi + 0.05 * span
    cell = float((hi - lo).max()) / conf.cells
    nx, ny = np.ceil((hi - lo) / cell).astype(int).clip(1)
    near = conf.near_m or 0.1 * float(np.hypot(*(hi - lo)))
    out = {'extent': [float(lo[0]), float(lo[0] + nx * cell), float(lo[1]),
                      float(lo[1] + ny * cell)], 'cell_m': cell, 'near_m': near,
           'distance': None, 'heading': None}
    if not len(cams):
        return out
    xs, ys = lo[0] + (np.arange(nx) + 0.5) * cell, lo[1] + (np.arange(ny) + 0.5) * cell
    centres = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    dist = np.empty(len(centres))
    covered = np.zeros((len(centres), conf.headings))
    h = 2 * np.pi * np.arange(conf.headings) / conf.headings
    hv = np.stack([np.cos(h), np.sin(h)], 1)
    has_dir = np.linalg.norm(dirs, axis=1) > 0
    sees = (dirs @ hv.T >= math.cos(math.radians(conf.angle_deg))) & has_dir[:, None]
    for s in range(0, len(centres), 1024):      # [1024, V] at a time: bounded memory
        d = np.linalg.norm(centres[s:s + 1024, None] - cams[None], axis=-1)
        dist[s:s + 1024] = d.min(1)
        covered[s:s + 1024] = (d <= near).astype(np.float64) @ sees.astype(np.float64)
    out['distance'] = dist.reshape(ny, nx)
    out['heading'] = (covered > 0).mean(1).reshape(ny, nx)
    return out


def _frames(meta: Dict[str, Any], num_views: Optional[int]) -> Dict[str, Any]:
    """Frames given, kept and dropped (by reason) as the map's metadata records them."""
    ds = meta.get('dataset') or {}
    kept = num_views if num_views is not None else ds.get('train_frames')
    out = {'source': 'dataset', 'input': kept, 'kept': kept, 'dropped': {}}
    if isinstance(meta.get('bag'), dict):
        bag = meta['bag']
        out = {'source': 'rosbag', 'input': bag.get('images'), 'kept': kept,
               'dropped': dict(bag.get('dropped') or {}), 'rules': bag.get('rules')}
    elif isinstance(meta.get('sfm'), dict):
        s = meta['sfm']
        reasons = s.get('unregistered') or {}
        by: Dict[str, int] = {}
        for r in (reasons.values() if isinstance(reasons, dict) else []):
            key = 'unregistered: ' + str(r).split(':')[0].split('(')[0].strip()
            by[key] = by.get(key, 0) + 1
        if not by and s.get('num_images') is not None and s.get('num_registered') is not None:
            by = {'unregistered': int(s['num_images']) - int(s['num_registered'])}
        out = {'source': 'video' if 'video' in s else 'images', 'input': s.get('num_images'),
               'kept': kept, 'dropped': by,
               'unregistered': reasons if isinstance(reasons, dict) else None}
    out['dataset'] = {k: ds.get(k) for k in ('path', 'format', 'train_frames')} if ds else None
    out['dropped_total'] = int(sum(out['dropped'].values()))
    return out


def _parts(sizes: Dict[str, int]) -> Dict[str, int]:
    """Return a map file's bytes by part, the field's and the view points' tensors summed."""
    out: Dict[str, int] = {}
    for k, v in sizes.items():
        name = k.split('.')[0] if k.startswith(('field.', 'points.')) else k
        out[name] = out.get(name, 0) + v
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def _fit(training: Dict[str, Any], worst: int) -> Dict[str, Any]:
    """Return the training fit: final loss, held-out scores and the fit per view if recorded."""
    per_view = training.get('view_fit')
    out = {'final_loss': training.get('final_loss'), 'steps': training.get('steps'),
           'selected_step': training.get('selected_step'),
           'validation': training.get('validation') or None, 'per_view': per_view,
           'mean_cosine': None, 'min_cosine': None, 'worst': None}
    if per_view:
        cos = np.array([v['cosine'] for v in per_view], dtype=np.float64)
        out.update(mean_cosine=round(float(cos.mean()), 4), min_cosine=round(float(cos.min()), 4),
                   worst=[per_view[i] for i in np.argsort(cos)[:worst]])
    return out


def summarize(m: mapfile.LiteLocMap, map_path: PathLike, grid: Dict[str, Any],
              up: Tuple[int, int], conf: ReportConf) -> Dict[str, Any]:
    """
    Return the report's summary of a map (the JSON file).

    :param m: the map, as :func:`liteloc_ros.mapfile.load_map` read it
    :param map_path: its file (for the size)
    :param grid: :func:`coverage_grid` of the map
    :param up: :func:`up_axis` of its cameras
    :param conf: settings
    :return: ``map``, ``file_bytes``, ``preset``, ``frames``, ``views``, ``gaussians``,
        ``feature_dim``, ``landmarks``, ``retrieval``, ``bounds``, ``up``, ``fit``,
        ``phases_s``, ``mapping_s``, ``coverage``
    """
    meta = m.meta
    training = meta.get('training') or {}
    v = int(m.views['T_cw'].shape[0]) if m.views else None
    phases = training.get('phase_s')
    if isinstance(meta.get('sfm'), dict) and meta['sfm'].get('sfm_s') is not None and phases:
        phases = dict({'sfm': meta['sfm']['sfm_s']}, **phases)
    d, h = grid['distance'], grid['heading']
    cov = {'near_m': round(grid['near_m'], 4), 'angle_deg': conf.angle_deg,
           'cell_m': round(grid['cell_m'], 4), 'cells': None if d is None else int(d.size)}
    if d is not None:
        cov.update(median_distance_m=round(float(np.median(d)), 4),
                   max_distance_m=round(float(d.max()), 4),
                   far_fraction=round(float((d > grid['near_m']).mean()), 4),
                   mean_heading_fraction=round(float(h.mean()), 4),
                   poor_heading_fraction=round(float((h < 0.25).mean()), 4))
    return {
        'map': str(Path(map_path).resolve()), 'file_bytes': Path(map_path).stat().st_size,
        'bytes_by_part': _parts(mapfile.size_breakdown(map_path)),
        'view_points': {'keyframes': int(m.points['frames'].numel()) if m.points else 0,
                        'points': int(m.points['uv'].shape[0]) if m.points else 0},
        'format_version': mapfile.FORMAT_VERSION, 'preset': meta.get('preset'),
        'frames': _frames(meta, v), 'views': v, 'gaussians': int(m.field.num),
        'feature_dim': int(m.field.dim), 'landmarks': int(m.landmark_ids.numel()),
        'retrieval': bool(m.retrieval), 'bounds': meta.get('bounds'),
        'up': ('+' if up[1] > 0 else '-') + _AXES[up[0]],
        'fit': _fit(training, conf.worst_views), 'phases_s': phases,
        'mapping_s': round(float(sum(phases.values())), 2) if phases else None,
        'coverage': cov,
    }


def _subsample(x: np.ndarray, n: int) -> np.ndarray:
    """At most ``n`` rows of ``x``, a seeded random subset beyond."""
    if len(x) <= n:
        return x
    return x[np.random.default_rng(0).choice(len(x), n, replace=False)]


def _pyplot():
    # matplotlib is optional and slow to import: only the report loads it, headless (Agg)
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def _panel(ax, grid: Dict[str, Any], image: Optional[np.ndarray], cmap: str, vmax: float,
           label: str, cams: np.ndarray, dirs: np.ndarray, fig, max_arrows: int) -> None:
    """Draw one top view: a shaded floor, the cameras' path and (some of) their headings."""
    if image is not None:
        im = ax.imshow(image, origin='lower', extent=grid['extent'], cmap=cmap, vmin=0,
                       vmax=vmax, interpolation='nearest', alpha=0.75)
        fig.colorbar(im, ax=ax, shrink=0.8, label=label)
    if len(cams):
        ax.plot(cams[:, 0], cams[:, 1], '-', color='tab:blue', lw=0.6, alpha=0.5)
        k = np.unique(np.linspace(0, len(cams) - 1, min(len(cams), max_arrows)).astype(int))
        ax.quiver(cams[k, 0], cams[k, 1], dirs[k, 0], dirs[k, 1], color='deepskyblue',
                  edgecolor='k', linewidth=0.4, angles='xy', scale_units='xy',
                  scale=1 / (3 * grid['cell_m']), width=0.005, label='mapping cameras')
    ax.set_xlim(grid['extent'][:2])
    ax.set_ylim(grid['extent'][2:])
    ax.set_aspect('equal')


def draw(path: Path, m: mapfile.LiteLocMap, grid: Dict[str, Any], up: Tuple[int, int],
         summary: Dict[str, Any], conf: ReportConf) -> Path:
    """
    Write the report's PNG: the two top views of the module docstring.

    :param path: the PNG to write
    :param m: the map; ``grid``: its :func:`coverage_grid`; ``up``: its :func:`up_axis`
    :param summary: its :func:`summarize` (the titles' numbers)
    :param conf: settings
    :return: ``path``
    """
    plt = _pyplot()
    ab = plane_axes(*up)
    cams, dirs = _cameras(m, ab)
    means = m.field.means.detach().cpu().numpy()
    pts = _subsample(means[:, list(ab)], conf.max_points)
    lm = means[m.landmark_ids.cpu().numpy()][:, list(ab)]
    fig, axes = plt.subplots(1, 2, figsize=(13, 6))
    near = grid['near_m']
    d = grid['distance']
    _panel(axes[0], grid, d, 'magma_r', max(2 * near, 1e-6),
           'distance to the nearest mapping camera (m)', cams, dirs, fig, conf.max_arrows)
    axes[0].scatter(pts[:, 0], pts[:, 1], s=0.3, c='0.35', alpha=0.4, lw=0,
                    label=f'Gaussians ({summary["gaussians"]:,})', rasterized=True)
    axes[0].scatter(lm[:, 0], lm[:, 1], s=2, c='tab:red', lw=0,
                    label=f'landmarks ({summary["landmarks"]:,})')
    axes[0].legend(loc='upper right', fontsize=7, markerscale=4)
    axes[0].set_title(f'{Path(summary["map"]).name}: {summary["views"] or 0} mapping views')
    _panel(axes[1], grid, d if d is None else grid['heading'], 'magma', 1.0,
           f'headings seen within {near:.2g} m and {conf.angle_deg:g} deg', cams, dirs, fig,
           conf.max_arrows)
    axes[1].set_title('viewing directions covered (dark: a query there is far from every '
                      'mapping view)', fontsize=9)
    for ax in axes:
        ax.set_xlabel(f'{_AXES[ab[0]]} (m)')
        ax.set_ylabel(f'{_AXES[ab[1]]} (m)')
    if d is None:
        axes[1].text(0.5, 0.5, 'this map holds no mapping cameras', ha='center',
                     transform=axes[1].transAxes)
    fig.suptitle(f'top view, looking down {summary["up"]}', fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=conf.dpi)
    plt.close(fig)
    return path


def _fmt(x: Any, unit: str = '') -> str:
    """Format a number for the markdown (``not recorded`` for None)."""
    if x is None:
        return 'not recorded'
    if isinstance(x, float):
        return f'{x:.4g}{unit}'
    return f'{x:,}{unit}' if isinstance(x, int) else f'{x}{unit}'


def to_markdown(s: Dict[str, Any], png_name: str) -> str:
    """
    Return the summary as markdown (the ``.md`` file).

    :param s: :func:`summarize`'s summary
    :param png_name: the PNG's file name, shown at the top
    """
    fr, fit, cov = s['frames'], s['fit'], s['coverage']
    dropped = ', '.join(f'{k} {v}' for k, v in fr['dropped'].items()) or 'none'
    lines = [f'# Map report: {Path(s["map"]).name}', '', f'![top view]({png_name})', '',
             f'- file: {s["map"]} ({s["file_bytes"] / 1e6:.2f} MB), preset {s["preset"]}',
             f'- frames ({fr["source"]}): {_fmt(fr["input"])} given, {_fmt(fr["kept"])} kept, '
             f'{fr["dropped_total"]} dropped ({dropped})',
             f'- Gaussians: {s["gaussians"]:,} ({s["feature_dim"]}-D features); landmarks: '
             f'{s["landmarks"]:,}; retrieval descriptors: {"yes" if s["retrieval"] else "no"}',
             f'- mapping cameras: {_fmt(s["views"])}; up axis {s["up"]}; keyframes with view '
             f'points: {s["view_points"]["keyframes"]} ({s["view_points"]["points"]:,} points)',
             '- size by part (MB): ' + ', '.join(f'{k} {v / 1e6:.2f}'
                                                 for k, v in s['bytes_by_part'].items()),
             f'- training: final loss {_fmt(fit["final_loss"])} after {_fmt(fit["steps"])} '
             f'steps; fit per view (mean cosine): mean {_fmt(fit["mean_cosine"])}, '
             f'min {_fmt(fit["min_cosine"])}']
    if s['phases_s']:
        lines += ['', '| phase | seconds |', '|---|---:|']
        lines += [f'| {k} | {v:.1f} |' for k, v in s['phases_s'].items()]
        lines += [f'| total | {s["mapping_s"]:.1f} |']
    else:
        lines += ['', 'Seconds per phase: not recorded.']
    if fit['worst']:
        lines += ['', 'Worst fitted views:', '', '| view | cosine | opaque | held out |',
                  '|---|---:|---:|---|']
        lines += [f'| {v["name"]} | {v["cosine"]:.3f} | {v["opaque"]:.2f} | '
                  f'{"yes" if v["held_out"] else "no"} |' for v in fit['worst']]
    if cov.get('cells'):
        lines += ['', f'Coverage ({cov["cells"]} floor cells of {cov["cell_m"]:.3g} m): median '
                  f'distance to the nearest mapping camera {cov["median_distance_m"]:.3g} m, '
                  f'max {cov["max_distance_m"]:.3g} m; {100 * cov["far_fraction"]:.0f} % of '
                  f'the cells are farther than {cov["near_m"]:.3g} m from every camera; '
                  f'{100 * cov["poor_heading_fraction"]:.0f} % see under a quarter of the '
                  f'headings within {cov["near_m"]:.3g} m and {cov["angle_deg"]:g} deg.']
    else:
        lines += ['', 'Coverage: this map holds no mapping cameras.']
    return '\n'.join(lines) + '\n'


def main(conf: ReportConf, map_path: PathLike, out_dir: Optional[PathLike] = None) -> Path:
    """
    Write the report of a map file: PNG, JSON and markdown beside it (or in ``out_dir``).

    :param conf: settings
    :param map_path: the ``.liteloc`` file
    :param out_dir: folder of the report (default: the map's)
    :return: the JSON summary's path
    :raises FileNotFoundError: when the map file does not exist
    :raises mapfile.MapFormatError: when it is not a readable map
    """
    logger.info('report conf: %s', asdict(conf))
    map_path = Path(map_path)
    m = mapfile.load_map(map_path)
    up = up_axis(m.views['T_cw'].numpy() if m.views else np.zeros((0, 4, 4)))
    ab = plane_axes(*up)
    cams, dirs = _cameras(m, ab)
    grid = coverage_grid(m.field.means.detach().cpu().numpy()[:, list(ab)], cams, dirs, conf)
    summary = summarize(m, map_path, grid, up, conf)
    paths = report_paths(map_path, out_dir)
    summary['png'] = paths['png'].name
    draw(paths['png'], m, grid, up, summary, conf)
    paths['json'].write_text(json.dumps(summary, indent=1))
    paths['md'].write_text(to_markdown(summary, paths['png'].name))
    logger.info('report of %s: %s, %s, %s', map_path, paths['png'], paths['json'], paths['md'])
    return paths['json']


def cli(argv: Optional[List[str]] = None) -> int:
    """``python -m liteloc_ros.mapping.report MAP [--out-dir DIR]``; bad input: one line, 2."""
    p = argparse.ArgumentParser(description='Draw the report of a LiteLoc map file.')
    p.add_argument('map', type=Path)
    p.add_argument('--out-dir', type=Path, default=None)
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO)
    try:
        main(ReportConf(), args.map, args.out_dir)
    except (mapfile.MapFormatError, FileNotFoundError) as e:
        print(f'report: error: {e}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    raise SystemExit(cli())
