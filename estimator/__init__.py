"""estimator: online refinement of the gyro calibration (augmented-state EKF) and the batch smoother."""
