r"""A whole log refined by the EKF run again with D's linearisation point at its previous answer.

An EKF linearises about its running estimate: a start far from the truth (a datasheet scale 5-8 % off on a fast
rotation) leaves attitude errors of several degrees before D has converged, and what the filter learns while
they last is biased by the linearisation, with a covariance that does not know it (BROAD re-read through a
10-bit converter: D_zz -1.9 % off with a 1-sigma of 0.23 % on trial 33).  A log on file can be filtered again.
Pass ``k`` starts the same filter from the same prior covariance ``P0`` but centred on the previous pass's
``D_{k-1}`` (the bias and every other state start as in pass 1), so it linearises about a D near the answer;
the prior that pass used is then moved back to the start's ``D0`` exactly as a linear-Gaussian posterior
moves with its prior mean::

    x = x_k + P_k P0^-1 [vec(D0 - D_{k-1}); 0]      (x = (vec D, b), row-major; P_k, P0 12 x 12 covariances)

so the log's information is counted once and the prior is the start's (a direction the log does not inform
returns to D0, one it informs keeps the log's value).  Passes stop when no parameter of ``x`` moved by more
than ``tol`` of its 1-sigma from the pass before (the answer is then that pass before, which the last one only
confirms), or after ``max_passes``.  This is Gauss-Newton on the
calibration with the EKF as the linear solver; the attitudes returned are those of the pass the answer is from
(filtered about its ``D_{k-1}``).  The online filter (:class:`estimator.ekf.GyroCalEKF` fed sample by sample) cannot do this: it
is for logs.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from initcal.model import GyroCalibration, parameter_vector

from .config import NoiseConfig, factory_prior
from .ekf import EKFResult, GyroCalEKF


@dataclass
class RelinearizedRun:
    """The outcome of :func:`run_relinearized`.

    ekf: the filter of the pass the answer is from (its counters, reference field, accelerometer estimates ...);
    result: its :class:`EKFResult` (attitudes, histories);
    calibration: (D, b) with the prior moved back to the start (formula in the module docstring) and that
        pass's 12 x 12 covariance, the filter's diagnostics, ``method`` "ekf";
    moves: per pass after the first, the largest change of a parameter of (vec D, b) from the previous pass,
        in its 1-sigma (the convergence measure); CAL.json's diagnostics ``passes`` (run), ``pass_used`` (the
        answer's) and ``pass_moves_sigma`` (these).
    """

    ekf: GyroCalEKF
    result: EKFResult
    calibration: GyroCalibration
    moves: list = field(default_factory=list)


def prior_moved_back(cal_k: GyroCalibration, lin_matrix, start: GyroCalibration):
    """(vec D, b) of a pass whose prior on D was centred on ``lin_matrix`` (3 x 3, output unit per rad/s) with the
    start's covariance, moved to the start's prior mean ``start.matrix``: ``x_k + P_k P0^-1 d`` with ``d = [vec(D0 - lin); 0]``
    (12,)."""
    P0 = np.asarray(start.covariance, dtype=float)
    d = np.concatenate([(np.asarray(start.matrix, dtype=float) - np.asarray(lin_matrix, dtype=float)).ravel(),
                        np.zeros(3)])
    return parameter_vector(cal_k.matrix, cal_k.bias) + np.asarray(cal_k.covariance, dtype=float) @ np.linalg.solve(P0, d)


#: passes at most, and the convergence tolerance (a pass that moves no parameter of (D, b) by this many of its
#: 1-sigma confirms the one before): ``gyrocal refine``'s defaults
MAX_PASSES = 4
TOL_SIGMA = 0.3


def run_relinearized(log, start: GyroCalibration, noise: NoiseConfig | None = None, max_passes: int = MAX_PASSES,
                     tol: float = TOL_SIGMA, **ekf_options) -> RelinearizedRun:
    """Filter ``log`` (an :class:`initcal.imulog.ImuLog`; frames and units as :class:`GyroCalEKF`'s) from
    ``start`` (D0, b0 and their 12 x 12 prior covariance; none: :func:`estimator.factory_prior` about D0, as
    :class:`GyroCalEKF` takes it), relinearised up to ``max_passes`` times (1: the plain EKF); ``tol`` (in 1-sigma)
    ends the passes early.  ``ekf_options``: as for :class:`GyroCalEKF`.  Returns :class:`RelinearizedRun`."""
    if start.covariance is None:
        start = replace(start, covariance=factory_prior(start.matrix))
    if max_passes < 1:
        raise ValueError(f"run_relinearized: max_passes must be at least 1, not {max_passes}")
    ekf = GyroCalEKF(start, noise, rate=log.rate, **ekf_options)
    res = ekf.run(log)
    cal = ekf.calibration
    x = parameter_vector(cal.matrix, cal.bias)
    moves, used = [], 1
    for k in range(2, max_passes + 1):
        lin = np.asarray(cal.matrix, dtype=float)
        ekf_k = GyroCalEKF(replace(start, matrix=lin), noise, rate=log.rate, **ekf_options)
        res_k = ekf_k.run(log)
        cal_k = ekf_k.calibration
        x_k = prior_moved_back(cal_k, lin, start)
        move = float(np.max(np.abs(x_k - x) / np.sqrt(np.diag(cal_k.covariance))))
        moves.append(move)
        if move < tol:
            # converged: the answer is the pass before, whose linearisation this one only confirms (a filter's
            # disturbance decisions may still differ in detail between two runs that agree on D)
            break
        ekf, res, x, used = ekf_k, res_k, x_k, k
        cal = replace(cal_k, matrix=x_k[:9].reshape(3, 3), bias=x_k[9:])
    cal.diagnostics = {**cal.diagnostics, "passes": 1 + len(moves), "pass_used": used, "pass_moves_sigma": moves}
    return RelinearizedRun(ekf, res, cal, moves)
