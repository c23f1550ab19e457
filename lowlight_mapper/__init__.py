"""lowlight_mapper: maps from dark construction-site recordings.

Stages (each a library function and a CLI step): read -> enhance -> track -> refine -> fuse ->
export -> evaluate. Heavy dependencies (torch, open3d, pycolmap, pyrealsense2) are imported
lazily inside the functions that need them, so ``import lowlight_mapper`` is cheap.

Pose convention (one for the whole project): ``world_from_cam`` is a 4x4 float64 matrix in
metres mapping camera coordinates (x right, y down, z forward, OpenCV) to world coordinates.
TUM files hold ``timestamp tx ty tz qx qy qz qw`` of ``world_from_cam``.
"""

__version__ = "0.1.0"

from .errors import ConfigError, InputError, LowlightMapperError  # noqa: F401
