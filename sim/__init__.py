"""gyrocal's simulator: calibration protocols, flights and sensors, with ground truth.

Frames: world = NED, body = sensor frame; quaternions body->NED, scalar first.  Units SI (rad/s, m/s^2,
magnetometer in uT).
"""
from .protocol import ProtocolConfig, about_vertical_session, handheld_protocol, paper_protocol
from .sensors import FIELD_NED, AccelModel, GyroModel, MagModel, simulate_imu
from .trajectory import GRAVITY_NED, G, Segment, Trajectory

__all__ = [
    "ProtocolConfig", "paper_protocol", "handheld_protocol", "about_vertical_session",
    "GyroModel", "AccelModel", "MagModel", "simulate_imu", "FIELD_NED",
    "Trajectory", "Segment", "G", "GRAVITY_NED",
]
