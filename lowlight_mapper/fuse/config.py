"""Config of the fuse stage (owned by the fuse package)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class FuseConfig:
    """Open3D tensor VoxelBlockGrid TSDF fusion (defaults sized for an Intel RealSense D435)."""

    enabled: bool = True
    voxel_size: float = 0.02  # metres
    trunc_voxels: float = 4.0  # truncation distance in voxels (4 x 2 cm = 8 cm)
    depth_min: float = 0.15  # metres; nearer pixels are dropped (D435 minimum range ~0.1-0.3 m)
    depth_max: float = 4.0  # metres (D435 useful range; its error grows with the square of depth)
    depth_scale: float = 1.0  # metres per unit of the depth the stage receives (Frame.depth_m: 1.0)
    weight_threshold: float = 3.0  # extract where at least this many observations agree
    # voxels per block edge: 8 hugs the truncation band tighter than 16 (about half the voxels per frame,
    # integration ~1.7x faster, same F-score on the demo: docs/notes/fuse.md)
    block_resolution: int = 8
    block_count: int = 16000  # initial hash map capacity in blocks, preallocated (16000 x 8^3 voxels = 160 MiB); grows on demand
    edge_filter_m: float = 0.1  # flying pixels: drop pixels whose 3x3 depth range exceeds this at 1 m (scaled by depth beyond 1 m); 0 = off
    device: str = "auto"  # auto | cpu | cuda
    # TSDF integration kernels: auto (numba on the CPU, Open3D on CUDA) | numba | open3d; the numba kernels
    # give the same volume bit for bit with ~2x less CPU (fuse/kernels.py)
    kernels: str = "auto"
    threads: int = 0  # threads of the numba integration kernel; 0 = one per core
    # which frames with a pose are integrated: motion (a frame once the camera moved min_translation_m
    # or turned min_rotation_deg since the last integrated one) | all (then every stride-th)
    select: str = "all"
    min_translation_m: float = 0.05  # select: motion
    min_rotation_deg: float = 5.0  # select: motion
    stride: int = 1  # select: all: integrate every n-th frame that has a pose
    max_dt: float = 0.005  # s: a trajectory pose belongs to the frame with a timestamp this close
    color_source: str = "auto"  # auto (enhanced frames, else recording) | enhanced | recording | none
    min_component_triangles: int = 200  # cleaning: drop smaller connected pieces
    decimate_triangles: int = 0  # > 0: also write mesh_decimated.ply with about this many triangles
    site_frame: bool = False  # fit the floor plane, make z point up (floor at z = 0, walls along x/y)
    point_cloud_voxel: float = 0.0  # > 0: voxel-downsample pointcloud.ply to this size (m)

    def validate(self) -> None:
        if not self.voxel_size > 0:
            raise ValueError(f"fuse.voxel_size must be > 0, got {self.voxel_size}")
        if not self.trunc_voxels >= 1:
            raise ValueError(f"fuse.trunc_voxels must be >= 1, got {self.trunc_voxels}")
        if not 0 <= self.depth_min < self.depth_max:
            raise ValueError(f"fuse: need 0 <= depth_min < depth_max, got {self.depth_min}, {self.depth_max}")
        if not self.depth_scale > 0:
            raise ValueError(f"fuse.depth_scale must be > 0, got {self.depth_scale}")
        if self.weight_threshold < 0:
            raise ValueError(f"fuse.weight_threshold must be >= 0, got {self.weight_threshold}")
        if self.block_resolution not in (8, 16, 32):
            raise ValueError(f"fuse.block_resolution must be 8, 16 or 32, got {self.block_resolution}")
        if self.block_count < 1:
            raise ValueError(f"fuse.block_count must be >= 1, got {self.block_count}")
        if self.edge_filter_m < 0:
            raise ValueError(f"fuse.edge_filter_m must be >= 0, got {self.edge_filter_m}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"fuse.device must be auto, cpu or cuda, got {self.device!r}")
        if self.kernels not in ("auto", "numba", "open3d"):
            raise ValueError(f"fuse.kernels must be auto, numba or open3d, got {self.kernels!r}")
        if self.threads < 0:
            raise ValueError(f"fuse.threads must be >= 0, got {self.threads}")
        if self.select not in ("all", "motion"):
            raise ValueError(f"fuse.select must be all or motion, got {self.select!r}")
        if self.min_translation_m < 0 or self.min_rotation_deg < 0:
            raise ValueError("fuse.min_translation_m and fuse.min_rotation_deg must be >= 0")
        if self.stride < 1:
            raise ValueError(f"fuse.stride must be >= 1, got {self.stride}")
        if self.max_dt <= 0:
            raise ValueError(f"fuse.max_dt must be > 0, got {self.max_dt}")
        if self.color_source not in ("auto", "enhanced", "recording", "none"):
            raise ValueError(f"fuse.color_source must be auto, enhanced, recording or none, got {self.color_source!r}")
        if self.min_component_triangles < 0 or self.decimate_triangles < 0 or self.point_cloud_voxel < 0:
            raise ValueError("fuse: min_component_triangles, decimate_triangles and point_cloud_voxel must be >= 0")
