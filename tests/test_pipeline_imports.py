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


def test_warm_plan_loads_only_what_the_stages_that_run_need():
    from lowlight_mapper import pipeline
    from lowlight_mapper.config import load_recipe

    rec = load_recipe("synthetic_site")
    full = pipeline.warm_plan(rec, pipeline.stage_names(pipeline.STAGES))
    assert "torch" not in full["modules"]  # UVLE-Net runs on OpenCV's DNN module on the CPU
    mods = full["modules"] + full["later"]
    assert "pycolmap" in mods and "open3d" in mods and "trimesh" not in mods  # trimesh: export imports it
    # the tracker's kernel before what refine and fuse need; the fusion's kernels after Open3D
    assert mods.index("lowlight_mapper.track.kernels:warm") < mods.index("pycolmap") < mods.index("open3d")
    assert mods.index("open3d") < mods.index("lowlight_mapper.fuse.kernels:warm")
    only_refine = pipeline.warm_plan(rec, ["30_refine"])
    names = only_refine["modules"] + only_refine["later"]
    assert "pycolmap" in names
    assert not any(n.startswith(("open3d", "trimesh", "lowlight_mapper.fuse", "lowlight_mapper.track")) for n in names)


def test_calls_among_the_modules_run_before_the_gate():
    out = _run("""
        import sys, time
        from lowlight_mapper import pipeline
        pipeline.warm_imports(modules=("json", "lowlight_mapper.track.kernels:warm"), later=("open3d",))
        t0 = time.time()
        while "lowlight_mapper.track.kernels" not in sys.modules and time.time() - t0 < 60:
            time.sleep(0.05)
        time.sleep(0.2)
        def compiled():  # called, not only imported (the module may still be half-initialised here)
            fn = getattr(sys.modules.get("lowlight_mapper.track.kernels"), "clear_discs", None)
            return fn is not None and len(fn.signatures) > 0

        while not compiled() and time.time() - t0 < 60:
            time.sleep(0.05)
        print("kernel", compiled(), "open3d", "open3d" in sys.modules)
        pipeline.warm_later()
    """)
    assert "kernel True open3d False" in out
