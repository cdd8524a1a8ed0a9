"""estimator: online refinement of the gyro calibration (augmented-state EKF) and the batch smoother.

:class:`GyroCalEKF` (:mod:`estimator.ekf`) estimates attitude (body->NED) together with the gyro's matrix D and
bias b of ``raw = D @ omega + b``; :func:`run_fast` / :func:`run_reference` (:mod:`estimator.runner`) filter a
whole log into named arrays (:class:`EKFResult`).  Noise parameters: :class:`NoiseConfig`.
"""
from .config import NoiseConfig
from .ekf import EKFOptions, GyroCalEKF
from .runner import EKFResult, run_fast, run_reference

__all__ = ["NoiseConfig", "GyroCalEKF", "EKFOptions", "EKFResult", "run_fast", "run_reference"]
