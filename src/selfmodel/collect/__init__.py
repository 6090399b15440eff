"""The depth rig in simulation: cameras, rendering, back-projection and fusion."""

from .fusion import DepthView, cloud_normals, fuse_clouds, fuse_depth_views
from .rig import CameraConfig, FusionConfig, NoiseConfig, RigConfig, paper_cameras
from .simulator import Observation, Simulator, pose_rng

__all__ = [
    "CameraConfig",
    "DepthView",
    "FusionConfig",
    "NoiseConfig",
    "Observation",
    "RigConfig",
    "Simulator",
    "cloud_normals",
    "fuse_clouds",
    "fuse_depth_views",
    "paper_cameras",
    "pose_rng",
]
