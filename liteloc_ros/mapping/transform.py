# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Similarity transforms of maps: ``liteloc-map --transform "s x y z qx qy qz qw"``.

:class:`Sim3` is ``new_from_old``: a point ``X`` of the old frame is ``s R X + t`` in the new
one. :func:`transform_map` moves a whole map into the new frame, so that a map can be put on a
robot's occupancy grid or given metric scale without rebuilding it:

- Gaussian means ``s R mu + t``, rotations ``q_R * q``, log-scales ``+ log s``; opacities,
  features, landmark ids (indices into the field) and the detector (it works on descriptor
  maps) are unchanged;
- metadata: ``bounds`` recomputed, ``training.scene_extent`` times ``s``, the SfM frame record
  (``frame.new_from_sfm``, :mod:`.sfm`) composed with the transform, and the transform appended
  to ``transforms``. The training cameras' record (``cameras``: fields of view and aspect
  ratios) does not change under a similarity.

Rendering the new map at ``T_cw`` moved by :meth:`Sim3.transform_pose` gives the features of
the old map at ``T_cw`` and its depth times ``s``, so the localizer needs nothing new. The map
is read and written with :mod:`liteloc_ros.mapfile` (atomic write).
"""

import copy
import dataclasses
import logging
import math
from pathlib import Path
from typing import Any, Dict, Sequence, Union

import numpy as np
import torch

from .. import mapfile
from ..gaussians.gaussian_field import GaussianField
from ..geometry import make_pose, project_to_so3, quat_to_rotmat, rotmat_to_quat

logger = logging.getLogger(__name__)

PathLike = Union[str, Path]
#: How far from 1 the norm of a quaternion typed on the command line may be (rounding).
QUAT_NORM_TOLERANCE = 1e-2


class TransformError(ValueError):
    """A malformed transform (the message says what is wrong)."""


@dataclasses.dataclass(frozen=True)
class Sim3:
    """
    A similarity transform ``new_from_old``: ``X_new = scale * R @ X_old + t``.

    :param scale: positive scale ``s`` (1 for a rigid motion).
    :param rotation: ``[3, 3]`` rotation ``R``.
    :param translation: ``[3]`` translation ``t`` (new frame, metres of the new frame).
    """

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def __post_init__(self):
        R = np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)
        t = np.asarray(self.translation, dtype=np.float64).reshape(3)
        s = float(self.scale)
        if not (math.isfinite(s) and s > 0):
            raise TransformError(f'scale must be positive and finite, got {self.scale!r}')
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            raise TransformError('rotation and translation must be finite')
        object.__setattr__(self, 'scale', s)
        object.__setattr__(self, 'rotation', project_to_so3(R))
        object.__setattr__(self, 'translation', t)

    @classmethod
    def identity(cls) -> 'Sim3':
        """Return the transform that changes nothing."""
        return cls(1.0, np.eye(3), np.zeros(3))

    @classmethod
    def parse(cls, text: str) -> 'Sim3':
        """
        Parse ``"s x y z qx qy qz qw"`` (ROS order: translation, then an xyzw quaternion).

        :param text: eight numbers separated by spaces or commas.
        :return: the transform.
        :raises TransformError: on a wrong count, a non-number, ``s <= 0`` or a quaternion whose
            norm is not 1 within :data:`QUAT_NORM_TOLERANCE`.
        """
        tokens = text.replace(',', ' ').split()
        if len(tokens) != 8:
            raise TransformError(f'expected 8 numbers "s x y z qx qy qz qw", got {len(tokens)} '
                                 f'in {text!r}')
        try:
            v = [float(x) for x in tokens]
        except ValueError:
            raise TransformError(f'not a number in {text!r}') from None
        if not all(math.isfinite(x) for x in v):
            raise TransformError(f'non-finite number in {text!r}')
        qx, qy, qz, qw = v[4:]
        n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        if abs(n - 1.0) > QUAT_NORM_TOLERANCE:
            raise TransformError(f'quaternion (qx qy qz qw) = {v[4:]} has norm {n:.4f}, not 1')
        return cls(v[0], quat_to_rotmat([qw, qx, qy, qz]), v[1:4])

    @classmethod
    def from_record(cls, rec: Dict[str, Any]) -> 'Sim3':
        """Inverse of :meth:`record`."""
        return cls(rec['scale'], quat_to_rotmat(rec['rotation_wxyz']), rec['translation'])

    def record(self) -> Dict[str, Any]:
        """JSON form stored in map metadata: ``{scale, rotation_wxyz, translation}``."""
        return {'scale': self.scale, 'rotation_wxyz': rotmat_to_quat(self.rotation).tolist(),
                'translation': self.translation.tolist()}

    def matrix(self) -> np.ndarray:
        """``[4, 4]`` matrix ``[[s R, t], [0, 1]]``."""
        return make_pose(self.scale * self.rotation, self.translation)

    def compose(self, other: 'Sim3') -> 'Sim3':
        """``self ∘ other``: apply ``other`` first, then ``self``."""
        return Sim3(self.scale * other.scale, self.rotation @ other.rotation,
                    self.scale * self.rotation @ other.translation + self.translation)

    def inverse(self) -> 'Sim3':
        """``old_from_new``."""
        R_inv = self.rotation.T
        return Sim3(1.0 / self.scale, R_inv, -(R_inv @ self.translation) / self.scale)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Points ``[..., 3]`` of the old frame in the new frame."""
        return self.scale * np.asarray(points, dtype=np.float64) @ self.rotation.T + \
            self.translation

    def transform_pose(self, T_cw: np.ndarray) -> np.ndarray:
        """
        Return the same camera in the new frame.

        :param T_cw: ``[4, 4]`` world-to-camera pose in the old frame.
        :return: ``[4, 4]`` world-to-camera pose in the new frame (centre ``s R c + t``,
            orientation ``R_cw R^T``); the camera sees the same image, depths times ``s``.
        """
        T_cw = np.asarray(T_cw, dtype=np.float64)
        R_cw = T_cw[:3, :3] @ self.rotation.T
        centre = self.apply(-T_cw[:3, :3].T @ T_cw[:3, 3])
        return make_pose(R_cw, -R_cw @ centre)


def _quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of ``(w, x, y, z)`` quaternions ``[4]`` and ``[N, 4]``."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], dim=-1)


def transform_field(field: GaussianField, sim: Sim3) -> GaussianField:
    """
    Return the field in the new frame (same Gaussians, same order).

    :param field: Gaussians in the old frame.
    :param sim: ``new_from_old``.
    :return: a new field: means ``s R mu + t``, quaternions ``q_R * q`` (norms kept), log-scales
        plus ``log s``; opacity logits and features are copies.
    """
    dev, dt = field.device, field.dtype
    R = torch.as_tensor(sim.rotation, dtype=torch.float64)
    t = torch.as_tensor(sim.translation, dtype=torch.float64)
    means = (sim.scale * field.means.double() @ R.T + t).to(device=dev, dtype=dt)
    q_R = torch.as_tensor(rotmat_to_quat(sim.rotation), dtype=torch.float64)
    quats = _quat_multiply(q_R, field.quats.double()).to(device=dev, dtype=dt)
    return GaussianField(means=means, quats=quats,
                         log_scales=field.log_scales + math.log(sim.scale),
                         opacity_logits=field.opacity_logits.clone(),
                         features=field.features.clone())


def transform_map(m: mapfile.LiteLocMap, sim: Sim3, source: str = '') -> mapfile.LiteLocMap:
    """
    Return the whole map in the new frame (see the module docstring for what changes).

    :param m: the map.
    :param sim: ``new_from_old``.
    :param source: where the map came from, recorded with the transform (e.g. its path).
    :return: a new map; ``m`` is not modified.
    """
    field = transform_field(m.field, sim)
    meta = copy.deepcopy(m.meta)
    meta['bounds'] = mapfile.bounds_record(field.means.double().cpu().numpy())
    training = meta.get('training')
    if isinstance(training, dict) and isinstance(training.get('scene_extent'), (int, float)):
        training['scene_extent'] = training['scene_extent'] * sim.scale
    frame = meta.get('frame')
    if isinstance(frame, dict) and isinstance(frame.get('new_from_sfm'), dict):
        frame['new_from_sfm'] = sim.compose(Sim3.from_record(frame['new_from_sfm'])).record()
    entry = {'new_from_old': sim.record()}
    if source:
        entry['source'] = source
    meta['transforms'] = list(meta.get('transforms', [])) + [entry]
    return mapfile.LiteLocMap(field=field, landmark_ids=m.landmark_ids.clone(),
                              detector_state=dict(m.detector_state), meta=meta,
                              views=transform_views(m.views, sim),
                              retrieval=dict(m.retrieval))  # image content: frame-free


def transform_views(views: Dict[str, torch.Tensor], sim: Sim3) -> Dict[str, torch.Tensor]:
    """
    Return a map's mapping cameras in the new frame: centres moved by ``sim``, axes turned.

    :param views: the map's ``views`` (may be empty).
    :param sim: ``new_from_old``.
    :return: new ``views``; intrinsics and sizes are kept.
    """
    if not views:
        return {}
    out = np.stack([sim.transform_pose(T) for T in views['T_cw'].double().numpy()])
    return {'T_cw': torch.as_tensor(out), 'K': views['K'].clone(),
            'size': views['size'].clone()}


def main(sim: Union[Sim3, str, Sequence[float]], map_path: PathLike, out_path: PathLike,
         overwrite: bool = False) -> Path:
    """
    Rewrite a map file in a new frame.

    :param sim: ``new_from_old``, or its ``"s x y z qx qy qz qw"`` string or 8 numbers.
    :param map_path: the existing map.
    :param out_path: the map to write (atomically; may be ``map_path`` itself with
        ``overwrite``).
    :param overwrite: replace an existing ``out_path``.
    :return: ``out_path``.
    :raises TransformError: for a malformed transform.
    :raises FileNotFoundError: when ``map_path`` does not exist.
    :raises FileExistsError: when ``out_path`` exists and ``overwrite`` is false.
    :raises liteloc_ros.mapfile.MapFormatError: when ``map_path`` is not a valid map.
    """
    if not isinstance(sim, Sim3):
        sim = Sim3.parse(sim if isinstance(sim, str) else ' '.join(str(x) for x in sim))
    map_path, out_path = Path(map_path), Path(out_path)
    if out_path.exists() and not overwrite:
        raise FileExistsError(f'{out_path}: exists (pass --overwrite to replace it)')
    m = mapfile.load_map(map_path)
    conf = m.meta.get('conf')
    half = isinstance(conf, dict) and conf.get('half_features') is True
    out = transform_map(m, sim, source=str(map_path.resolve()))
    mapfile.save_map(out_path, out, half_features=half)
    logger.info('transformed %s -> %s by new_from_old %s', map_path, out_path, sim.record())
    return out_path
