"""Config of the fuse stage (owned by the fuse package)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class FuseConfig:
    """Open3D VoxelBlockGrid TSDF fusion."""

    enabled: bool = True
    voxel_size: float = 0.02  # metres
    trunc_voxels: float = 4.0  # truncation distance in voxels
    depth_min: float = 0.15  # metres
    depth_max: float = 4.0  # metres (D435 useful range)
    weight_threshold: float = 3.0  # extract where at least this many observations agree
    block_resolution: int = 16
    block_count: int = 40000  # initial hash map capacity (grows on demand)
    edge_filter_m: float = 0.1  # drop depth pixels with a neighbour this much nearer/farther (flying pixels)
    device: str = "auto"  # auto | cpu | cuda
    stride: int = 1  # integrate every n-th frame
    min_component_triangles: int = 200  # cleaning: drop smaller connected pieces
    decimate_triangles: int = 0  # > 0: also write a decimated viewing copy with this many triangles
    site_frame: bool = False  # fit the floor plane, make z point up
