"""``report.html``: one self-contained page per run (opens offline; figures are inline PNGs).

Sections: the numbers (``report.json``: metrics, recording, outputs), the trajectory seen from
above (against ground truth, aligned, with the ATE when known), keyframes and loop closures,
per-frame brightness before and after enhancement, tracking over time (corners, tracked,
inliers, status), the darkest frames before and after, the plan view of the mesh and the stage
timings. Every section reads documented files of the run directory; one that is missing or
unreadable becomes a note, never a failed report.

Figures use matplotlib's object API with the Agg canvas (no pyplot, no global backend switch).
"""

from __future__ import annotations

import base64
import csv
import html
import io
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

STATUS_COLOURS = {"tracked": "#4caf50", "relocalised": "#ff9800", "lost": "#e53935", "new_segment": "#1e88e5"}

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0;background:#f4f5f7;color:#222}
header{background:#20242c;color:#fff;padding:18px 28px}
header h1{margin:0 0 4px 0;font-size:22px} header p{margin:0;color:#c8ccd4;font-size:13px}
main{padding:16px 28px;max-width:1280px}
section{background:#fff;border-radius:6px;padding:14px 18px;margin:0 0 16px 0;box-shadow:0 1px 2px rgba(0,0,0,.08)}
h2{font-size:17px;margin:0 0 10px 0}
table{border-collapse:collapse;font-size:13px} td,th{padding:3px 10px;border-bottom:1px solid #e6e8eb;text-align:left}
th{background:#fafbfc} td.num{text-align:right;font-variant-numeric:tabular-nums}
img{max-width:100%;height:auto} .note{color:#777;font-size:13px}
.cards{display:flex;flex-wrap:wrap;gap:10px}
.card{background:#f7f8fa;border-radius:6px;padding:8px 14px;min-width:130px}
.card b{display:block;font-size:20px} .card span{font-size:12px;color:#666}
.thumbs{display:grid;grid-template-columns:repeat(2,1fr);gap:6px} .thumbs figure{margin:0}
figcaption{font-size:12px;color:#555}
details{margin:6px 0} summary{cursor:pointer;font-weight:600;font-size:14px}
"""

# sets data-figures on <body> once every image decoded (checked by the headless-browser test)
SCRIPT = """
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var ok = imgs.filter(function (i) { return i.complete && i.naturalWidth > 0; }).length;
  document.body.setAttribute('data-figures', ok + '/' + imgs.length);
});
"""


# --------------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------------


def _figure(w: float = 9.0, h: float = 3.2):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> str:
    import warnings

    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # tight_layout on a gridspec with an outside legend
        fig.tight_layout()
    fig.savefig(buf, format="png")
    return _img_tag(buf.getvalue(), "image/png")


def _img_tag(data: bytes, mime: str, alt: str = "figure", width: int | None = None) -> str:
    w = f' width="{width}"' if width else ""
    return f'<img alt="{html.escape(alt)}"{w} src="data:{mime};base64,{base64.b64encode(data).decode()}">'


def _read_csv(path: Path) -> dict[str, list[str]]:
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {k: [r[k] for r in rows] for k in rows[0]}


def _num(col: list[str]) -> np.ndarray:
    out = np.full(len(col), np.nan)
    for i, v in enumerate(col):
        try:
            out[i] = float(v)
        except (TypeError, ValueError):
            pass
    return out


def _fmt(v: Any) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if v != v:
            return "–"
        a = abs(v)
        return f"{v:.4f}" if a < 0.1 else (f"{v:.3f}" if a < 100 else f"{v:.1f}")
    if v is None:
        return "–"
    return html.escape(str(v))


def flatten(d: Any, prefix: str = "") -> list[tuple[str, Any]]:
    """Nested dict -> [("a.b", value)] for scalar leaves (short lists kept as text)."""
    out = []
    if isinstance(d, dict):
        for k, v in d.items():
            out += flatten(v, f"{prefix}.{k}" if prefix else str(k))
    elif isinstance(d, (list, tuple)):
        if len(d) <= 8 and all(not isinstance(x, (dict, list)) for x in d):
            out.append((prefix, ", ".join(_fmt(x) for x in d)))
    else:
        out.append((prefix, d))
    return out


def _table(rows: list[tuple[str, Any]], head: tuple[str, str] = ("", "")) -> str:
    h = f"<tr><th>{head[0]}</th><th>{head[1]}</th></tr>" if any(head) else ""
    body = "".join(
        f"<tr><td>{html.escape(k)}</td><td class=\"num\">{v if isinstance(v, str) else _fmt(v)}</td></tr>" for k, v in rows)
    return f"<table>{h}{body}</table>"


def _section(title: str, body: str, sid: str) -> str:
    return f'<section id="{sid}"><h2>{html.escape(title)}</h2>{body}</section>'


def _note(text: str) -> str:
    return f'<p class="note">{html.escape(text)}</p>'


# --------------------------------------------------------------------------------------------
# sections
# --------------------------------------------------------------------------------------------


def _top_view_axes(points: np.ndarray) -> np.ndarray:
    """(3, 2) projection onto the plane of largest spread (a robot moves on a floor: that is the top view)."""
    c = points - points.mean(0)
    _, _, vt = np.linalg.svd(c, full_matrices=False)
    return vt[:2].T


def trajectory_section(root: Path, summary: dict) -> str:
    from ..geometry import Trajectory, associate_timestamps, umeyama

    from ..pipeline import best_trajectory_path

    rel = ((summary.get("files") or {}).get("trajectory.tum") or {}).get("from")
    src = root / rel if rel and (root / rel).is_file() else best_trajectory_path(root)
    if src is None:
        return _note("no trajectory in this run")
    est = Trajectory.read_tum(src, allow_empty=True)
    if len(est) == 0:
        return _note(f"{src.relative_to(root)} has no poses (tracking never started)")
    gt = None
    gt_file = root / "60_evaluate" / "groundtruth.tum"
    if gt_file.is_file():
        gt = Trajectory.read_tum(gt_file)
    else:
        gt = _groundtruth_of(summary)
    vo_file = root / "20_track" / "trajectory.tum"
    vo = Trajectory.read_tum(vo_file, allow_empty=True) if vo_file.is_file() and vo_file != src else None
    vo = vo if vo is not None and len(vo) else None
    metrics = summary.get("metrics") or {}
    fig = _figure(6.5, 5.2)
    ax = fig.add_subplot(1, 1, 1)
    title = f"{src.relative_to(root)}: {len(est)} poses"
    p_est = est.positions_xyz
    if gt is not None and len(gt) >= 3:
        ia, ib = associate_timestamps(est.timestamps, gt.timestamps, 0.02)
        if len(ia) >= 3:
            align = (metrics.get("align") or "sim3")
            S = umeyama(p_est[ia], gt.positions_xyz[ib], with_scale=align != "se3")
            p_est = S.apply_points(p_est)
            if vo is not None:
                iv, jv = associate_timestamps(vo.timestamps, gt.timestamps, 0.02)
                vo_p = umeyama(vo.positions_xyz[iv], gt.positions_xyz[jv], with_scale=align != "se3").apply_points(
                    vo.positions_xyz) if len(iv) >= 3 else None
            else:
                vo_p = None
            P = _top_view_axes(gt.positions_xyz)
            g2 = (gt.positions_xyz - gt.positions_xyz.mean(0)) @ P
            ax.plot(g2[:, 0], g2[:, 1], "-", color="#888", lw=2.5, label="ground truth")
            if vo_p is not None:
                v2 = (vo_p - gt.positions_xyz.mean(0)) @ P
                ax.plot(v2[:, 0], v2[:, 1], "-", color="#ff9800", lw=1, alpha=0.8, label="VO (20_track)")
            e2 = (p_est - gt.positions_xyz.mean(0)) @ P
            ax.plot(e2[:, 0], e2[:, 1], "-", color="#1e88e5", lw=1.4, label=f"estimate ({align} aligned)")
            ate = metrics.get("ate_rmse_m")
            if ate is not None:
                title += f", ATE RMSE {ate:.3f} m"
            _loops_overlay(ax, root, est, lambda q: (S.apply_points(q) - gt.positions_xyz.mean(0)) @ P)
        else:
            gt = None
    if gt is None or len(gt) < 3:
        P = _top_view_axes(p_est) if len(p_est) >= 3 else np.eye(3)[:, :2]
        mu = p_est.mean(0)
        e2 = (p_est - mu) @ P
        if vo is not None and len(vo) >= 3:
            v2 = (vo.positions_xyz - mu) @ P
            ax.plot(v2[:, 0], v2[:, 1], "-", color="#ff9800", lw=1, alpha=0.8, label="VO (20_track)")
        ax.plot(e2[:, 0], e2[:, 1], "-", color="#1e88e5", lw=1.4, label="estimate")
        _loops_overlay(ax, root, est, lambda q: (q - mu) @ P)
    ax.plot(e2[:1, 0], e2[:1, 1], "o", color="#2e7d32", label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("m")
    ax.set_ylabel("m")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    ax.set_title(title, fontsize=10)
    out = _png(fig) + _note("Seen from above: the plane of the trajectory's largest spread. Keyframes are dots, "
                            "loop closures red lines.")
    errs = root / "60_evaluate" / "ate_errors.csv"
    if errs.is_file():
        c = _read_csv(errs)
        t, e = _num(c.get("timestamp", [])), _num(c.get("error_m", []))
        if len(t):
            fig = _figure(9, 2.4)
            ax = fig.add_subplot(1, 1, 1)
            ax.plot(t - t[0], e * 100, color="#e53935", lw=1)
            ax.set_xlabel("time, s")
            ax.set_ylabel("ATE, cm")
            ax.grid(alpha=0.3)
            ax.set_title("position error over time (after alignment)", fontsize=10)
            out += _png(fig)
    return out


def _groundtruth_of(summary: dict):
    """Ground truth beside the recording (ARCHITECTURE.md sidecars) when 60_evaluate kept none."""
    from ..geometry import Trajectory

    rec = summary.get("recording")
    if not rec:
        return None
    p = Path(rec)
    for cand in (p.with_suffix("").with_name(p.with_suffix("").name + ".groundtruth.tum"), p / "groundtruth.txt"):
        if cand.is_file():
            try:
                return Trajectory.read_tum(cand)
            except Exception:
                return None
    return None


def read_loops(path: Path) -> list[tuple[int, int]]:
    """Frame-index pairs of ``30_refine/loops.txt``.

    The columns are named by the header comment (``# kf_a kf_b frame_a frame_b ...``: the
    ``frame_a`` / ``frame_b`` columns are used); without one, the first two columns are frame indices.
    """
    out = []
    if not path.is_file():
        return out
    ca, cb = 0, 1
    for ln in path.read_text().splitlines():
        s = ln.strip()
        if s.startswith("#"):
            names = s.lstrip("#").split()
            if "frame_a" in names and "frame_b" in names:
                ca, cb = names.index("frame_a"), names.index("frame_b")
            continue
        if not s:
            continue
        parts = s.replace(",", " ").split()
        try:
            out.append((int(float(parts[ca])), int(float(parts[cb]))))
        except (ValueError, IndexError):
            continue
    return out


def _frame_positions(root: Path, est) -> dict[int, np.ndarray]:
    """frame index -> estimated position, through 20_track/frames.csv timestamps."""
    f = root / "20_track" / "frames.csv"
    if not f.is_file():
        return {}
    cols = _read_csv(f)
    if "index" not in cols or "timestamp" not in cols:
        return {}
    idx = _num(cols["index"]).astype(int)
    ts = _num(cols["timestamp"])
    from ..geometry import associate_timestamps

    ia, ib = associate_timestamps(ts, est.timestamps, 0.005)
    return {int(idx[i]): est.positions_xyz[j] for i, j in zip(ia, ib)}


def _loops_overlay(ax, root: Path, est, to2d) -> None:
    pos = _frame_positions(root, est)
    if not pos:
        return
    kf_file = root / "20_track" / "keyframes.txt"
    if kf_file.is_file():
        kfs = []
        for ln in kf_file.read_text().splitlines():
            parts = ln.split()
            if parts and not ln.startswith("#"):
                try:
                    kfs.append(int(float(parts[0])))
                except ValueError:
                    pass
        pts = np.array([pos[k] for k in kfs if k in pos])
        if len(pts):
            q = to2d(pts)
            ax.plot(q[:, 0], q[:, 1], ".", color="#333", ms=3, label=f"keyframes ({len(kfs)})")
    loops = read_loops(root / "30_refine" / "loops.txt")
    drawn = 0
    for a, b in loops:
        if a in pos and b in pos:
            q = to2d(np.array([pos[a], pos[b]]))
            ax.plot(q[:, 0], q[:, 1], "-", color="#e53935", lw=1.2, label="loop closure" if drawn == 0 else None)
            drawn += 1


def brightness_section(root: Path) -> str:
    f = root / "10_enhance" / "brightness.csv"
    if not f.is_file():
        return _note("no 10_enhance/brightness.csv")
    c = _read_csv(f)
    idx = _num(c.get("index", []))
    fig = _figure(9, 3)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(idx, _num(c.get("raw_mean", [])), color="#555", lw=1, label="raw")
    ax.plot(idx, _num(c.get("enhanced_mean", [])), color="#fbc02d", lw=1.4, label="enhanced")
    ax.set_xlabel("frame")
    ax.set_ylabel("mean grey level (0-255)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ms = _num(c.get("ms", []))
    note = f"Enhancement: median {np.nanmedian(ms):.1f} ms/frame." if len(ms) and np.isfinite(ms).any() else ""
    return _png(fig) + (_note(note) if note else "")


def tracking_section(root: Path) -> str:
    f = root / "20_track" / "frames.csv"
    if not f.is_file():
        return _note("no 20_track/frames.csv")
    c = _read_csv(f)
    idx = _num(c.get("index", []))
    has_ms = "ms" in c
    fig = _figure(9, 4.6 if has_ms else 3.6)
    gs = fig.add_gridspec(3 if has_ms else 2, 1, height_ratios=[5, 2, 1] if has_ms else [5, 1], hspace=0.08)
    ax = fig.add_subplot(gs[0])
    for name, col in (("corners", "#90a4ae"), ("tracked", "#1e88e5"), ("inliers", "#43a047")):
        if name in c:
            ax.plot(idx, _num(c[name]), lw=1, color=col, label=name)
    if "keyframe" in c:
        kf = idx[_num(c["keyframe"]) > 0]
        ax.vlines(kf, 0, 1, transform=ax.get_xaxis_transform(), color="#333", alpha=0.15, lw=0.6, label="keyframe")
    ax.set_ylabel("count")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, ncol=4, loc="upper right")
    ax.tick_params(labelbottom=False)
    if has_ms:  # the tracker's time per frame (the pipeline's track stage draws no stats.png of its own)
        mx = fig.add_subplot(gs[1], sharex=ax)
        mx.plot(idx, _num(c["ms"]), lw=0.8, color="#8e24aa")
        mx.set_ylabel("ms / frame")
        mx.grid(alpha=0.3)
        mx.tick_params(labelbottom=False)
    bx = fig.add_subplot(gs[-1], sharex=ax)
    st = c.get("status", [])
    for s, col in STATUS_COLOURS.items():
        m = np.array([x == s for x in st])
        if m.any():
            bx.bar(idx[m], 1, width=1.0, color=col, label=s)
    bx.set_yticks([])
    bx.set_xlabel("frame")
    bx.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.9))
    counts = {s: sum(1 for x in st if x == s) for s in STATUS_COLOURS}
    table = _table([(k, v) for k, v in counts.items()] + [("frames", len(st))], ("status", "frames"))
    return _png(fig) + table


def thumbnails_section(root: Path, summary: dict, n: int = 3) -> str:
    """The darkest frames: raw (from the recording) beside enhanced (10_enhance/frames)."""
    import cv2

    from ..io.framestore import FrameStore

    f = root / "10_enhance" / "brightness.csv"
    if not f.is_file():
        return _note("no 10_enhance/brightness.csv")
    c = _read_csv(f)
    idx = _num(c.get("index", [])).astype(int)
    raw = _num(c.get("raw_mean", []))
    if not len(idx):
        return _note("no frames")
    darkest = [int(idx[i]) for i in np.argsort(raw)[:n]]
    store = FrameStore(root / "10_enhance" / "frames")
    raw_imgs = _raw_frames(summary, sorted(darkest))
    cells = []
    for i in darkest:
        enh = store.color(i, raw_imgs.get(i)) if store.root.is_dir() else None
        if enh is None and store.root.is_dir():
            try:
                enh = store.grey(i)
            except Exception:
                enh = None
        for label, img in (("raw", raw_imgs.get(i)), ("enhanced", enh)):
            if img is None:
                cells.append(f"<figure>{_note(f'frame {i} {label}: not available')}</figure>")
                continue
            img = _thumb(img)
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR) if img.ndim == 3 else img,
                                   [cv2.IMWRITE_JPEG_QUALITY, 85])
            mean = float(np.mean(img))
            cells.append(f"<figure>{_img_tag(buf.tobytes(), 'image/jpeg', f'frame {i} {label}')}"
                         f"<figcaption>frame {i}, {label} (mean {mean:.1f})</figcaption></figure>")
    return f'<div class="thumbs">{"".join(cells)}</div>'


def _thumb(img: np.ndarray, width: int = 480) -> np.ndarray:
    import cv2

    h, w = img.shape[:2]
    if w <= width:
        return img
    return cv2.resize(img, (width, int(round(h * width / w))), interpolation=cv2.INTER_AREA)


def _raw_frames(summary: dict, indices: list[int]) -> dict[int, np.ndarray]:
    rec = summary.get("recording")
    if not rec or not Path(rec).exists():
        return {}
    try:
        from ..config import from_dict, Recipe
        from ..io.open import open_sequence

        recipe = None
        rp = Path(summary.get("run_dir", "")) / "recipe.yaml"
        if rp.is_file():
            import yaml

            recipe = from_dict(Recipe, yaml.safe_load(rp.read_text()), "")
        out = {}
        with open_sequence(rec, recipe) as seq:
            if seq.random_access:
                for i in indices:
                    fr = seq[i]
                    out[i] = fr.color_u8 if fr.color_u8 is not None else fr.grey_u8
            else:
                want = set(indices)
                for fr in seq:
                    if fr.index in want:
                        out[fr.index] = fr.color_u8 if fr.color_u8 is not None else fr.grey_u8
                    if fr.index >= max(indices):
                        break
        return out
    except Exception as e:
        log.warning("report: raw frames not read from %s: %s", rec, e)
        return {}


def plan_section(root: Path) -> str:
    for rel in ("50_export/plan.png",):
        p = root / rel
        if p.is_file():
            return _img_tag(p.read_bytes(), "image/png", "plan view") + _note(f"{rel}: top-down orthographic view of "
                                                                               "the mesh.")
    return _note("no plan view (50_export/plan.png): no mesh in this run")


def timings_section(summary: dict) -> str:
    rows = []
    names, secs, cached = [], [], []
    for name, st in summary.get("stages", {}).items():
        if st.get("status") == "not applicable":
            rows.append((name, f"not applicable ({html.escape(str(st.get('reason', '')))})"))
            continue
        s = float(st.get("seconds") or 0.0)
        names.append(name)
        secs.append(s)
        cached.append(st.get("status") == "cached")
        extra = []
        if not cached[-1] and st.get("cpu_seconds"):
            extra.append(f"CPU {float(st['cpu_seconds']):.2f} s")
        if not cached[-1] and st.get("peak_rss_mib"):  # the process's high-water mark when the stage ended
            extra.append(f"process peak {float(st['peak_rss_mib']):.0f} MiB")
        rows.append((name, f"{s:.2f} s" + (" (cached: time of the run that made it)" if cached[-1] else "")
                     + (f" ({', '.join(extra)})" if extra else "")))
    out = ""
    if names:
        fig = _figure(7, 0.45 * len(names) + 0.8)
        ax = fig.add_subplot(1, 1, 1)
        y = np.arange(len(names))[::-1]
        ax.barh(y, secs, color=["#b0bec5" if c else "#1e88e5" for c in cached])
        ax.set_yticks(y)
        ax.set_yticklabels(names, fontsize=9)
        ax.set_xlabel("seconds (grey: cached)")
        ax.grid(alpha=0.3, axis="x")
        out = _png(fig)
    return out + _table(rows, ("stage", "time")) + _note(f"wall time of this invocation: "
                                                        f"{summary.get('wall_seconds', 0):.1f} s")


HEADLINE = (("ate_rmse_m", "ATE RMSE", "m"), ("ate_se3_rmse_m", "ATE (SE(3))", "m"), ("vo_ate_rmse_m", "VO ATE", "m"),
            ("rpe_trans_rmse_m", "RPE trans", "m"), ("fscore", "mesh F-score", ""), ("accuracy_m", "accuracy", "m"),
            ("completeness_m", "completeness", "m"))


def _stage_seconds(summary: dict) -> float:
    return float(sum(float(s.get("seconds") or 0) for s in (summary.get("stages") or {}).values()))


def numbers_section(summary: dict) -> str:
    """Headline cards: accuracy against ground truth (when known), the recording, the run's totals."""
    m = summary.get("metrics") or {}
    cards = []
    for key, label, unit in HEADLINE:
        v = m.get(key)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            if key == "fscore" and m.get("fscore_threshold_m"):
                label += f" @{m['fscore_threshold_m'] * 100:.0f} cm"
            cards.append(f'<div class="card"><b>{_fmt(float(v))} {unit}</b><span>{label}</span></div>')
    info = summary.get("info") or {}
    res = info.get("resolution")
    for value, label in ((info.get("frames"), "frames"), (info.get("sensor"), "sensor"),
                         (f"{res[0]}x{res[1]}" if res else None, "resolution"),
                         (f"{info['rate_hz']:.0f} Hz" if info.get("rate_hz") else None, "rate"),
                         (f"{_stage_seconds(summary):.0f} s", "time of all stages")):
        if value is not None:
            cards.append(f'<div class="card"><b>{_fmt(value)}</b><span>{label}</span></div>')
    out = f'<div class="cards">{"".join(cards)}</div>'
    st = summary.get("stages", {})
    refine = (st.get("30_refine") or {}).get("outputs") or {}
    fuse = (st.get("40_fuse") or {}).get("outputs") or {}
    track = (st.get("20_track") or {}).get("outputs") or {}
    rows = [(k, v) for k, v in (
        ("frames with a pose", track.get("with_pose")), ("tracking lost (frames)", track.get("lost")),
        ("keyframes", refine.get("keyframes", track.get("keyframes"))), ("loop closures", refine.get("loops_found")),
        ("sparse points", refine.get("points")), ("mesh triangles", fuse.get("triangles")),
        ("mesh area (m²)", fuse.get("area_m2"))) if v is not None]
    if rows:
        out += _table(rows)
    if not m:
        out += _note("No ground truth with this recording: no accuracy figures.")
    return out


def all_numbers_section(summary: dict) -> str:
    """Everything of report.json, folded: metrics, stage outputs, files, the recording."""
    m = summary.get("metrics") or {}
    info = summary.get("info") or {}
    parts = []
    if m:
        parts.append("<details><summary>metrics (60_evaluate/metrics.json)</summary>" + _table(flatten(m)) + "</details>")
    stage_rows = []
    for name, st in summary.get("stages", {}).items():
        for k, v in flatten(st.get("outputs") or {}):
            stage_rows.append((f"{name}.{k}", v))
    if stage_rows:
        parts.append("<details><summary>stage outputs</summary>" + _table(stage_rows) + "</details>")
    files = [(k, f"{v['bytes'] / 1e6:.2f} MB (from {html.escape(v['from'])})") for k, v in
             (summary.get("files") or {}).items()]
    if files:
        parts.append("<details open><summary>files</summary>" + _table(files) + "</details>")
    parts.append("<details><summary>recording</summary>" +
                 _table(flatten({k: v for k, v in info.items() if k != "extra"})) + "</details>")
    return "".join(parts) + _note("The same numbers are in report.json beside this page.")


# --------------------------------------------------------------------------------------------
# the page
# --------------------------------------------------------------------------------------------


def render_report(root: str | Path, summary: dict) -> str:
    """The HTML text of a run's report."""
    root = Path(root)
    sections = [
        ("Numbers", "numbers", lambda: numbers_section(summary)),
        ("Trajectory, keyframes and loops (top view)", "trajectory", lambda: trajectory_section(root, summary)),
        ("Brightness per frame, raw and enhanced", "brightness", lambda: brightness_section(root)),
        ("Tracking over time", "tracking", lambda: tracking_section(root)),
        ("Darkest frames, before and after", "darkest", lambda: thumbnails_section(root, summary)),
        ("Plan view of the mesh", "plan", lambda: plan_section(root)),
        ("Stage timings", "timings", lambda: timings_section(summary)),
        ("All numbers", "all-numbers", lambda: all_numbers_section(summary)),
    ]
    body = []
    for title, sid, fn in sections:
        try:
            content = fn()
        except Exception as e:  # one broken input costs one section, not the report
            log.warning("report section %r failed: %s: %s", title, type(e).__name__, e)
            log.debug("report section failure", exc_info=True)
            content = _note(f"not available: {type(e).__name__}: {e}")
        body.append(_section(title, content, sid))
    embedded = json.dumps(summary, default=str).replace("</", "<\\/")  # safe inside <script>
    rec = summary.get("recording") or "?"
    title = f"lowlight-mapper run: {Path(rec).name}"
    sub = (f"recording {html.escape(rec)} · recipe {html.escape(str(summary.get('recipe')))} · "
           f"lowlight-mapper {html.escape(str(summary.get('lowlight_mapper')))} · {html.escape(str(summary.get('finished')))}")
    return (f"<!DOCTYPE html><html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{html.escape(title)}</title><style>{CSS}</style><script>{SCRIPT}</script></head>"
            f"<body><header><h1>{html.escape(title)}</h1><p>{sub}</p></header><main>{''.join(body)}</main>"
            f"<script type=\"application/json\" id=\"report-json\">"
            f"{embedded}</script></body></html>")


def write_report(root: str | Path, summary: dict | None = None, out_path: str | Path | None = None) -> Path:
    """Write ``report.html`` for run directory ``root`` (``summary``: its report.json, read when None)."""
    from ..run import atomic_write_text

    root = Path(root)
    if summary is None:
        summary = json.loads((root / "report.json").read_text())
    out = Path(out_path) if out_path else root / "report.html"
    return atomic_write_text(out, render_report(root, summary))
