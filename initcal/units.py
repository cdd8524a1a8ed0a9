"""Physical constants and unit factors shared by every package (SI)."""
import math

#: Standard gravity, m/s^2.
G = 9.80665
#: One degree in radians.
DEG = math.pi / 180.0
