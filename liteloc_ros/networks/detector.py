# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Scene-specific keypoint detector (STDLoc): a small CNN on the dense descriptor map.

Resolution. The network runs on the stride-8 descriptor grid (``[D, H/8, W/8]``, e.g. 80x60 for
a 640x480 input) and its last layer predicts ``upsample**2`` logits per cell that a pixel
shuffle turns into a score map at stride ``8 / upsample`` (default ``upsample = 2``: a stride-4
score map, 160x120 for 640x480). The finer grid gives keypoints 4 px apart instead of 8 px at a
negligible cost (only the 1x1 output layer grows).

Architecture: 1x1 conv ``D -> 128``, 3x3 ``128 -> 64``, 3x3 ``64 -> 32``, 1x1 ``32 -> u^2``,
SiLU between layers, sigmoid at the end (STDLoc's four layers; the first is 1x1 to keep the
CPU cost at a few ms, ``docs/decisions/mapping-and-rendering.md``).

Keypoints (:func:`detect`) are returned in input-image pixels with the +0.5 pixel-centre
convention (``docs/conventions.md``): score cell ``(i, j)`` of a map at stride ``s`` covers
input pixels ``[s j, s j + s) x [s i, s i + s)`` and its keypoint is ``(s (j + 0.5),
s (i + 0.5))``. The NMS radius is counted in score-map cells.
"""

from typing import Dict, Tuple

import torch
from torch import nn
import torch.nn.functional as F

DESCRIPTOR_STRIDE = 8


class SceneDetector(nn.Module):
    """
    Keypoint score map from a dense descriptor map.

    :param dim: descriptor dimension D.
    :param upsample: sub-cells per descriptor cell along each axis (score stride is
        ``8 / upsample`` input pixels). Stored in the state dict, so a loaded detector keeps it.
    """

    def __init__(self, dim: int, upsample: int = 2):
        super().__init__()
        if dim <= 0 or upsample <= 0:
            raise ValueError(f'invalid detector dim {dim} or upsample {upsample}')
        self.dim = int(dim)
        self.conv1 = nn.Conv2d(dim, 128, 1)
        self.conv2 = nn.Conv2d(128, 64, 3, padding=1)
        self.conv3 = nn.Conv2d(64, 32, 3, padding=1)
        self.conv4 = nn.Conv2d(32, upsample * upsample, 1)
        self.register_buffer('upsample_factor', torch.tensor(int(upsample), dtype=torch.int64))

    @property
    def upsample(self) -> int:
        """Sub-cells per descriptor cell along each axis."""
        return int(self.upsample_factor.item())

    @property
    def stride(self) -> float:
        """Input-image pixels per score-map cell."""
        return DESCRIPTOR_STRIDE / self.upsample

    @classmethod
    def from_state_dict(cls, state: Dict[str, torch.Tensor]) -> 'SceneDetector':
        """
        Build a detector with the dimensions stored in ``state`` and load it.

        :param state: a :meth:`state_dict` of a :class:`SceneDetector`.
        :return: the detector in eval mode.
        :raises ValueError: when ``state`` is not a detector state dict.
        """
        try:
            dim = int(state['conv1.weight'].shape[1])
            up = int(state['upsample_factor'].item())
        except (KeyError, AttributeError, IndexError) as e:
            raise ValueError(f'not a SceneDetector state dict (missing {e})') from e
        net = cls(dim, up)
        try:
            net.load_state_dict(state, strict=True)
        except RuntimeError as e:
            raise ValueError(f'detector state dict does not fit SceneDetector({dim}): {e}') from e
        return net.eval()

    def logits(self, desc: torch.Tensor) -> torch.Tensor:
        """
        Pre-sigmoid scores.

        :param desc: descriptor maps ``[B, D, h, w]`` (or ``[D, h, w]``).
        :return: logits ``[B, 1, h u, w u]``.
        """
        if desc.dim() == 3:
            desc = desc[None]
        if desc.shape[1] != self.dim:
            raise ValueError(f'detector expects {self.dim}-D descriptors, got {desc.shape[1]}')
        x = F.silu(self.conv1(desc))
        x = F.silu(self.conv2(x))
        x = F.silu(self.conv3(x))
        return F.pixel_shuffle(self.conv4(x), self.upsample)

    def forward(self, desc: torch.Tensor) -> torch.Tensor:
        """
        Keypoint probabilities.

        :param desc: descriptor maps ``[B, D, h, w]`` (or ``[D, h, w]``).
        :return: scores in ``(0, 1)``, ``[B, 1, h u, w u]``.
        """
        return torch.sigmoid(self.logits(desc))

    @torch.inference_mode()
    def detect(self, desc: torch.Tensor, nms_radius: int = 4,
               top_k: int = 2048) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """
        Keypoints of one descriptor map.

        :param desc: descriptor map ``[D, h, w]``.
        :param nms_radius: NMS radius in score-map cells.
        :param top_k: maximum number of keypoints.
        :return: ``(uv [K, 2] input pixels, idx [K] flat score-map indices, scores [K])``,
            strongest first.
        """
        scores = self(desc)[0, 0]
        uv, idx = detect(scores, nms_radius, top_k, stride=self.stride)
        return uv, idx, scores.reshape(-1)[idx]


def detect(scores: torch.Tensor, nms_radius: int = 4, top_k: int = 2048,
           stride: float = 1.0, threshold: float = 0.0) -> Tuple[torch.Tensor, torch.Tensor]:
    """
    Non-maximum suppression and top-k selection on a score map.

    :param scores: score map ``[H, W]``.
    :param nms_radius: a cell survives when it is the maximum of its
        ``(2 r + 1) x (2 r + 1)`` window (score-map cells; 0 disables NMS).
    :param top_k: maximum number of keypoints (``<= 0``: all).
    :param stride: input-image pixels per score-map cell.
    :param threshold: minimum score of a keypoint.
    :return: ``(uv [K, 2] float32 input pixels (+0.5 convention), idx [K] int64 flat indices
        into scores)``, by decreasing score.
    """
    if scores.dim() != 2:
        raise ValueError(f'scores must be [H, W], got {tuple(scores.shape)}')
    s = scores.detach().float()
    H, W = s.shape
    if nms_radius > 0:
        r = int(nms_radius)
        pooled = F.max_pool2d(s[None, None], 2 * r + 1, stride=1, padding=r)[0, 0]
        keep = (s == pooled) & (s > threshold)
    else:
        keep = s > threshold
    idx = torch.nonzero(keep.reshape(-1), as_tuple=False).reshape(-1)
    vals = s.reshape(-1)[idx]
    if 0 < top_k < idx.numel():
        vals, order = torch.topk(vals, top_k)
    else:
        vals, order = torch.sort(vals, descending=True)
    idx = idx[order]
    rows = torch.div(idx, W, rounding_mode='floor')
    cols = idx - rows * W
    uv = torch.stack([(cols.float() + 0.5) * stride, (rows.float() + 0.5) * stride], dim=1)
    return uv, idx
