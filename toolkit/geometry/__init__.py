"""Sensor geometry: rigid poses, the GNSS/IMU trajectory and the camera model.

Frames (written down once, used everywhere):

* **world** — the manifest's CRS (e.g. UTM), right-handed, z up, metres, float64.
* **body** — the vehicle's IMU frame: x forward, y left, z up. A trajectory pose maps body -> world.
* **camera** — OpenCV's: x right, y down, z along the optical axis. A camera's mounting maps
  camera -> body (lever arm = camera centre in body coordinates; boresight = rotation
  body_from_camera).
* **scanner** — the simulator's laser frame, mounted on the body the same way as a camera.
"""

from .pose import Pose, rotation_from_rpy, rpy_from_rotation
from .trajectory import Trajectory
from .camera import Camera, Projection

__all__ = ["Pose", "rotation_from_rpy", "rpy_from_rotation", "Trajectory", "Camera", "Projection"]
