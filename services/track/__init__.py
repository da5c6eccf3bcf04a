"""The track stage: one Kalman filter per keypoint (UKF by default), with an outlier gate."""
