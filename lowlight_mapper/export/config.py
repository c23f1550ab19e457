"""Config of the export stage (owned by the export package)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ExportConfig:
    """Exported artefacts."""

    mesh_formats: tuple[str, ...] = ("ply", "glb", "obj")  # any of ply | obj | glb (vertex colours in all)
    glb_y_up: bool = True  # GLB follows glTF's +Y-up convention (the mesh's up axis becomes +Y); PLY/OBJ keep the project frame
    plan_view: bool = True  # top-down orthographic image of the mesh (plan.png)
    plan_px_per_m: float = 100.0  # plan resolution (reduced when the image would exceed plan_max_px)
    plan_max_px: int = 6000  # longest side of plan.png, pixels
    plan_shading: str = "height"  # height (colour ramp + legend) | color (the mesh's vertex colours)
    plan_cut_height_m: float = 1.8  # leave out surfaces wholly above floor + this (ceilings); 0 = no cut
    plan_trajectory: bool = True  # draw the camera path on the plan
    point_cloud: bool = True  # fused point cloud as PLY
    sparse: bool = True  # copy the COLMAP model (sparse/) and the sparse cloud (sparse.ply) from the refine stage
    sparse_images: bool = True  # write the images the COLMAP model names (images/, enhanced grey PNG) so COLMAP's GUI opens it

    def validate(self) -> None:
        bad = [f for f in self.mesh_formats if f.lower() not in ("ply", "obj", "glb")]
        if bad:
            raise ValueError(f"export.mesh_formats: unknown {bad} (known: ply, obj, glb)")
        if not self.plan_px_per_m > 0:
            raise ValueError(f"export.plan_px_per_m must be > 0, got {self.plan_px_per_m}")
        if self.plan_max_px < 64:
            raise ValueError(f"export.plan_max_px must be >= 64, got {self.plan_max_px}")
        if self.plan_shading not in ("height", "color"):
            raise ValueError(f"export.plan_shading must be height or color, got {self.plan_shading!r}")
        if self.plan_cut_height_m < 0:
            raise ValueError(f"export.plan_cut_height_m must be >= 0, got {self.plan_cut_height_m}")
