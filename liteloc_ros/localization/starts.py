# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Starts of the dense stage and the log of what it made of them, for the result.

A query is tried from several starts in turn (the sparse hypotheses, the prior, the retrieved
mapping views); :class:`AttemptLog` keeps each one's outcome so that a result can say which
starts were tried and why none was kept.
"""

from typing import List, Optional, Tuple

import numpy as np

from .dense import DenseOutcome
from .dense_view import DenseView
from .results import DenseAttempt
from .sparse import Hypothesis

#: A start of the dense stage: ``(kind, T_start, sparse hypothesis or None)``.
Start = Tuple[str, np.ndarray, Optional[Hypothesis]]


class AttemptLog:
    """The dense stage's attempts on one query: what the result reports of them."""

    def __init__(self):
        self.attempts: List[DenseAttempt] = []
        self.reasons: List[str] = []
        self.iterations = 0
        self.view: Optional[DenseView] = None

    def add(self, kind: str, T_start: np.ndarray, hyp: Optional[Hypothesis],
            out: DenseOutcome) -> None:
        """Record one start and what the dense stage did with it."""
        self.iterations += out.iterations
        self.view = out.view
        kept = out.best is not None
        T0 = np.array(T_start, dtype=np.float64)
        if hyp is None:
            self.attempts.append(DenseAttempt(T0, kind, 0, 0, False, kept, out.reason))
        else:
            self.attempts.append(DenseAttempt(
                T0, kind, hyp.estimate.num_inliers, hyp.estimate.num_matches, hyp.supported,
                kept, out.reason, hyp.covariance))
        self.reasons.append(out.reason)

    def summary(self, reason: str) -> str:
        """Why no start was kept (``reason``: why the sparse stage gave none)."""
        if not self.attempts:
            return reason or 'no pose'
        kinds = [a.source for a in self.attempts]
        n = len(kinds)
        what = ', '.join(f'{kinds.count(k)} {k}' for k in dict.fromkeys(kinds))
        what = f'{what} poses' if n > 1 else f'the {kinds[0]} pose'
        return f'dense stage did not confirm {what} ({self.reasons[0]})'
