"""estimator: online refinement of the gyro calibration (augmented-state EKF) and the batch smoother.

:class:`GyroCalEKF` (:mod:`estimator.ekf`) estimates attitude (body->NED) and world-frame velocity together with
the gyro's matrix D and bias b of ``raw = D @ omega + b``; its arithmetic is the compiled kernels of
:mod:`estimator.core`.  ``GyroCalEKF.run(log)`` filters a whole log into named arrays (:class:`EKFResult`).
Every knob: :class:`NoiseConfig` (with the presets ``handheld``, ``vehicle``, ``bench``) and
:class:`EKFOptions`; the broad prior on (D, b): :func:`factory_prior`.  A log on file can be filtered again
about the previous pass's D (:func:`run_relinearized`, :mod:`estimator.relinearize`; ``gyrocal refine``'s
default).
"""
from .config import PROFILES, EKFOptions, NoiseConfig, factory_prior, noise_from_rest
from .ekf import EKFResult, GyroCalEKF
from .relinearize import RelinearizedRun, run_relinearized

__all__ = ["NoiseConfig", "EKFOptions", "PROFILES", "GyroCalEKF", "EKFResult", "factory_prior", "noise_from_rest",
           "run_relinearized", "RelinearizedRun"]
