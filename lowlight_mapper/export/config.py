"""Config of the export stage (owned by the export package)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ExportConfig:
    """Exported artefacts."""

    mesh_formats: tuple[str, ...] = ("ply", "glb", "obj")
    plan_view: bool = True  # top-down orthographic image of the mesh
    plan_px_per_m: float = 100.0
    point_cloud: bool = True  # fused point cloud as PLY
