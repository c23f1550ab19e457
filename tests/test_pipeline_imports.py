"""The pipeline's background imports: Open3D without dash/plotly, and the later modules held back."""

from __future__ import annotations

import subprocess
import sys
import textwrap


def _run(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


def test_open3d_without_dash_until_its_plotly_viewer_is_used():
    out = _run("""
        import sys
        from lowlight_mapper.pipeline import defer_open3d_plotly
        assert defer_open3d_plotly()
        import numpy as np, open3d as o3d
        print("dash_loaded", "dash" in sys.modules, "plotly_loaded", "plotly" in sys.modules)
        # Open3D works as usual ...
        mesh = o3d.geometry.TriangleMesh.create_box()
        print("triangles", len(mesh.triangles))
        # ... and its plotly viewer still does: the real module is loaded on first use
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.random.default_rng(0).random((50, 3))))
        fig = o3d.visualization.get_plotly_fig([pcd])
        print("figure", type(fig).__name__, len(fig.data), "dash_loaded", "dash" in sys.modules)
        print("draw_plotly callable", callable(o3d.visualization.draw_plotly))
        assert not defer_open3d_plotly()  # Open3D is loaded: nothing to do any more
    """)
    assert "dash_loaded False plotly_loaded False" in out
    assert "triangles 12" in out
    assert "figure Figure 1 dash_loaded True" in out
    assert "draw_plotly callable True" in out


def test_later_imports_wait_for_the_gate():
    out = _run("""
        import sys, time
        from lowlight_mapper import pipeline
        pipeline.warm_imports(modules=("json",), later=("open3d",))
        time.sleep(1.0)
        print("before", "open3d" in sys.modules)
        pipeline.warm_later()
        t0 = time.time()
        while "cpu_s" not in pipeline.WARM_STATS and time.time() - t0 < 60:
            time.sleep(0.05)
        print("after", "open3d" in sys.modules, "dash", "dash" in sys.modules)
    """)
    assert "before False" in out
    assert "after True dash False" in out
