"""HiGHS glue shared by every LP/MILP in the project (polytope support functions, the chance
LPs, particle MILPs, set ray shooting, shields): a silent instance and one way to pass a model.
"""

from __future__ import annotations

import os
import sys
from typing import Mapping, Optional

import numpy as np
import scipy.sparse as sp

__all__ = ["new_highs", "highs_model"]

_BANNER_DONE = False


def new_highs(options: Optional[Mapping] = None):
    """A silent ``highspy.Highs`` (``output_flag`` off); the one-time licence banner printed
    by the first instance of a process is sent to /dev/null. ``options`` are set on it."""
    global _BANNER_DONE
    import highspy

    if _BANNER_DONE:
        h = highspy.Highs()
    else:
        _BANNER_DONE = True
        h = None
        try:
            sys.stdout.flush()
            fd = sys.__stdout__.fileno() if sys.__stdout__ is not None else 1
            saved = os.dup(fd)
        except (OSError, ValueError, AttributeError):
            h = highspy.Highs()
        if h is None:
            try:
                with open(os.devnull, "w") as devnull:
                    os.dup2(devnull.fileno(), fd)
                    try:
                        h = highspy.Highs()
                    finally:
                        os.dup2(saved, fd)
            finally:
                os.close(saved)
    h.setOptionValue("output_flag", False)
    for key, value in (options or {}).items():
        h.setOptionValue(key, value)
    return h


def highs_model(A, cost, col_lower, col_upper, row_lower, row_upper, *, maximize: bool = False,
                integrality=None, options: Optional[Mapping] = None, highs=None):
    """A HiGHS instance holding  min/max costᵀx  s.t.  row_lower ≤ A x ≤ row_upper,
    col_lower ≤ x ≤ col_upper  (±inf allowed anywhere; ``integrality``: a bool mask of
    integer columns for a MILP). ``A`` may be dense or scipy-sparse. Raises ``RuntimeError``
    when HiGHS rejects the model; solving is the caller's (``h.run()``)."""
    import highspy

    inf = highspy.kHighsInf
    A = sp.csc_matrix(A, dtype=float)
    A.eliminate_zeros()
    A.sort_indices()
    n_rows, n_cols = A.shape
    fin = lambda v, s, n: np.where(np.isfinite(v), v, s * inf) * np.ones(n)  # noqa: E731
    h = new_highs(options) if highs is None else highs
    lp = highspy.HighsLp()
    lp.num_col_, lp.num_row_ = n_cols, n_rows
    lp.col_cost_ = np.asarray(cost, dtype=float) * np.ones(n_cols)
    lp.col_lower_ = fin(np.asarray(col_lower, dtype=float), -1, n_cols)
    lp.col_upper_ = fin(np.asarray(col_upper, dtype=float), 1, n_cols)
    lp.row_lower_ = fin(np.asarray(row_lower, dtype=float), -1, n_rows)
    lp.row_upper_ = fin(np.asarray(row_upper, dtype=float), 1, n_rows)
    mat = lp.a_matrix_
    mat.format_ = highspy.MatrixFormat.kColwise
    mat.num_col_, mat.num_row_ = n_cols, n_rows
    mat.start_ = A.indptr.astype(np.int32)
    mat.index_ = A.indices.astype(np.int32)
    mat.value_ = A.data.astype(float)
    lp.sense_ = highspy.ObjSense.kMaximize if maximize else highspy.ObjSense.kMinimize
    if integrality is not None:
        mask = np.asarray(integrality, dtype=bool)
        lp.integrality_ = [highspy.HighsVarType.kInteger if b else highspy.HighsVarType.kContinuous for b in mask]
    if h.passModel(lp) == highspy.HighsStatus.kError:
        raise RuntimeError("HiGHS rejected the model (passModel failed)")
    return h
