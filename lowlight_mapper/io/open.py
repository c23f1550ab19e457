"""Format detection and the single entry point :func:`open_sequence`."""

from __future__ import annotations

import logging
from pathlib import Path

from ..errors import InputError

log = logging.getLogger(__name__)

FORMATS = ("euroc", "tum", "7scenes", "bag", "images", "video")


def detect_format(path: str | Path) -> str:
    """Name of the recording format at ``path``: one of :data:`FORMATS`.

    Folders: ``mav0/`` or ``cam0/data.csv`` -> euroc, ``rgb.txt`` -> tum, ``frame-*.color.*`` ->
    7scenes, other images -> images. Files: ``.bag`` -> bag, video extensions -> video.
    """
    from .images import IMAGE_EXTS, VIDEO_EXTS, list_images

    p = Path(path)
    if not p.exists():
        raise InputError(p, "no such file or folder")
    if p.is_file():
        ext = p.suffix.lower()
        if ext == ".bag":
            return "bag"
        if ext in VIDEO_EXTS:
            return "video"
        if ext == ".db3":
            raise InputError(p, "ROS2 .db3 recordings are not supported; record or convert to a ROS1 .bag")
        if ext in IMAGE_EXTS:
            raise InputError(p, "a single image is not a recording; give the folder of images")
        raise InputError(p, f"unknown recording format {ext or '(no extension)'!r} "
                            "(expected .bag, a video file or a folder)")
    if (p / "mav0").is_dir() or (p / "cam0" / "data.csv").is_file():
        return "euroc"
    if (p / "rgb.txt").is_file():
        return "tum"
    if any(c.name.startswith("frame-") and ".color." in c.name for c in p.iterdir()):
        return "7scenes"
    if list_images(p):
        return "images"
    raise InputError(p, "folder holds no recording (no mav0/, rgb.txt, frame-*.color.*, or images)")


def open_sequence(path: str | Path, recipe=None):
    """Open any supported recording as a streaming :class:`~lowlight_mapper.io.base.Sequence`.

    ``recipe.reader`` picks the format (``auto`` detects it) and the frames (start/stop/stride);
    ``recipe.camera`` gives intrinsics to formats that carry none and overrides others.
    """
    from .common import check_camera, check_reader

    p = Path(path)
    fmt = getattr(getattr(recipe, "reader", None), "format", "auto") or "auto"
    if recipe is not None:
        check_reader(getattr(recipe, "reader", None))
        check_camera(getattr(recipe, "camera", None))
    if not p.exists():
        raise InputError(p, "no such file or folder")
    if fmt == "auto":
        fmt = detect_format(p)
    elif fmt in FORMATS:
        check_recipe_format(p, fmt, recipe)
    if fmt not in FORMATS:
        raise InputError(p, f"reader.format {fmt!r} unknown (one of auto, {', '.join(FORMATS)})")
    if fmt == "euroc":
        from .euroc import EurocSequence as cls
    elif fmt == "tum":
        from .tum import TumSequence as cls
    elif fmt == "7scenes":
        from .sevenscenes import SevenScenesSequence as cls
    elif fmt == "bag":
        from .bag import BagSequence as cls
    elif fmt == "images":
        from .images import ImageFolderSequence as cls
    else:
        from .images import VideoSequence as cls
    if fmt in ("bag", "video") and not p.is_file():
        raise InputError(p, f"{fmt} recordings are files, this is a folder")
    if fmt not in ("bag", "video") and not p.is_dir():
        raise InputError(p, f"{fmt} recordings are folders, this is a file")
    seq = cls(p, recipe)
    log.debug("opened %s: %s, %d frames", p, fmt, len(seq))
    return seq


#: the shipped recipe of each format (what ``--recipe auto`` picks: ``pipeline.auto_recipe``)
FORMAT_RECIPES = {"bag": "realsense_d435", "tum": "tum_rgbd", "7scenes": "sevenscenes", "euroc": "euroc_mono"}


def check_recipe_format(p: Path, fmt: str, recipe) -> None:
    """A recipe that names a format (``reader.format: 7scenes``) on a recording of another format.

    Reading a ``.bag`` with the 7-Scenes reader used to fail with "7scenes recordings are folders, this
    is a file", and a TUM folder with "no frame-NNNNNN.color.{png,jpg} files": true, but silent on the
    cause. Now the message names both formats and the way out. Only a recording whose own format is
    recognised is refused; a folder the detector does not know is left to the forced reader.
    """
    try:
        actual = detect_format(p)
    except InputError:
        return
    if actual == fmt or (fmt == "images" and actual == "7scenes"):
        return  # a 7-Scenes colour folder read as plain images is a valid choice
    name = getattr(recipe, "name", None) or "the recipe"
    mine = FORMAT_RECIPES.get(actual)
    hint = f"use --recipe {mine}" if mine else "use a recipe for it"
    raise InputError(p, f"this is a {actual} recording but recipe {name!r} reads {fmt} (reader.format: {fmt}); "
                        f"{hint}, or --set reader.format=auto to apply this recipe anyway (its camera and reader "
                        "settings, e.g. depth_scale, then apply to this recording too)")
