"""Typed, frozen stage configs and the recipe; strict YAML load and dump.

A recipe is a YAML mapping with one section per stage (``camera``, ``reader``, ``enhance``,
``track``, ``refine``, ``fuse``, ``export``, ``evaluate``). Each section is a frozen dataclass
defined next to its stage (``lowlight_mapper/<stage>/config.py``); every field has a default and a
comment. Loading is strict: an unknown key or a value of the wrong type raises
:class:`~lowlight_mapper.errors.ConfigError` naming the key and the file. ``--set a.b=value``
overrides any field (the value is parsed as YAML: ``--set fuse.voxel_size=0.03``).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, Literal, Optional, get_args, get_origin

import yaml

from .enhance.config import EnhanceConfig
from .errors import ConfigError
from .evaluate.config import EvaluateConfig
from .export.config import ExportConfig
from .fuse.config import FuseConfig
from .refine.config import RefineConfig
from .track.config import TrackConfig

_PKG = Path(__file__).resolve().parent
#: recipes shipped with the project: the repository's ``recipes/`` (editable install / checkout)
RECIPE_DIR = (_PKG.parent / "recipes") if (_PKG.parent / "recipes").is_dir() else (_PKG / "recipes")


@dataclass(frozen=True)
class CameraConfig:
    """Intrinsics for formats that carry none (TUM, image folders, videos) or to override a file's.

    Leave a field ``null`` to use what the recording says.
    """

    fx: Optional[float] = None  # focal length x, pixels
    fy: Optional[float] = None  # focal length y, pixels
    cx: Optional[float] = None  # principal point x, pixels (default: image centre)
    cy: Optional[float] = None  # principal point y, pixels (default: image centre)
    dist: Optional[tuple[float, ...]] = None  # OpenCV k1 k2 p1 p2 [k3]; null = none / from file
    depth_fx: Optional[float] = None  # depth camera focal length (7-Scenes: 585) when it differs
    depth_fy: Optional[float] = None
    depth_cx: Optional[float] = None
    depth_cy: Optional[float] = None
    depth_to_color_x_m: float = 0.0  # baseline of the depth camera to the colour camera along +x


@dataclass(frozen=True)
class ReaderConfig:
    """How a recording is read."""

    format: str = "auto"  # auto | euroc | tum | 7scenes | bag | images | video
    start: int = 0  # first frame used
    stop: Optional[int] = None  # one past the last frame used (null = to the end)
    stride: int = 1  # use every n-th frame
    undistort: bool = True  # undistort images with known distortion (EuRoC)
    euroc_camera: str = "cam0"  # cam0 | cam1
    register_depth: bool = True  # reproject depth into the colour camera when they differ (7-Scenes)
    align_depth: bool = True  # RealSense bag: align depth to the colour stream
    tum_max_dt: float = 0.02  # TUM association: max timestamp difference, s (TUM tools: 0.02)
    depth_scale: Optional[float] = None  # metres per depth unit; null = format default / from file
    rate_hz: Optional[float] = None  # image folders without timestamps: assumed frame rate (default 30)


@dataclass(frozen=True)
class Recipe:
    """A whole pipeline configuration (one YAML file in ``recipes/``)."""

    name: str = "default"
    description: str = ""
    camera: CameraConfig = field(default_factory=CameraConfig)
    reader: ReaderConfig = field(default_factory=ReaderConfig)
    enhance: EnhanceConfig = field(default_factory=EnhanceConfig)
    track: TrackConfig = field(default_factory=TrackConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    fuse: FuseConfig = field(default_factory=FuseConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)


# --------------------------------------------------------------------------------------------
# strict conversion
# --------------------------------------------------------------------------------------------


def _type_name(tp: Any) -> str:
    if get_origin(tp) in (typing.Union, types.UnionType):  # Optional[int] -> "int or null"
        return " or ".join("null" if a is type(None) else _type_name(a) for a in get_args(tp))
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _convert(value: Any, tp: Any, where: str) -> Any:
    """Check/convert a YAML value against a type annotation; raise ConfigError naming ``where``."""
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(value, a, where)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}")
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(f"{where}: expected one of {list(get_args(tp))}, got {value!r}")
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(args) != len(value):
                raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
            out = [_convert(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args))]
        else:
            a = args[0] if args else Any
            out = [_convert(v, a, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        return dict(value)
    if is_dataclass(tp):
        return from_dict(tp, value, where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r}")
    return value


def from_dict(cls: type, data: Any, where: str = "recipe") -> Any:
    """Build dataclass ``cls`` from a mapping, strictly (unknown keys and wrong types are errors)."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in fields(cls)}
    for k in data:
        if k not in known:
            raise ConfigError(f"{where}: unknown key {k!r} (known: {', '.join(sorted(known))})")
    kwargs = {}
    for f in fields(cls):
        if f.name in data:
            kwargs[f.name] = _convert(data[f.name], hints[f.name], f"{where}.{f.name}" if where else f.name)
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if callable(validate):
        try:
            validate()
        except (ValueError, AssertionError) as e:
            raise ConfigError(f"{where}: {e}") from None
    return obj


def to_dict(obj: Any) -> Any:
    """Dataclass -> plain YAML/JSON-safe types (tuples become lists)."""
    if is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _parse_set(item: str) -> tuple[list[str], Any]:
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected key=value, e.g. fuse.voxel_size=0.03")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"--set {item!r}: empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() != "" else None
    except yaml.YAMLError:
        value = raw
    return key.split("."), value


def apply_overrides(data: dict, overrides: list[str] | None) -> dict:
    """Apply ``a.b=value`` strings to a nested mapping (a copy)."""
    import copy

    data = copy.deepcopy(data) if data else {}
    for item in overrides or []:
        keys, value = _parse_set(item)
        node = data
        for k in keys[:-1]:
            nxt = node.get(k)
            if nxt is None:
                nxt = node[k] = {}
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {item!r}: {k!r} is not a section")
            node = nxt
        node[keys[-1]] = value
    return data


def resolve_recipe_path(name_or_path: str | Path) -> Path:
    """A recipe given as a path, or as a name of a file in ``recipes/`` (with or without .yaml)."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") and p.is_file():
        return p
    if p.is_file():
        return p
    for base in (RECIPE_DIR, Path.cwd() / "recipes"):
        for cand in (base / f"{name_or_path}.yaml", base / str(name_or_path)):
            if cand.is_file():
                return cand
    raise ConfigError(f"{name_or_path}: no such recipe file or recipe name (see 'lowlight-mapper recipes')")


def load_recipe(name_or_path: str | Path | None = None, overrides: list[str] | None = None) -> Recipe:
    """Load a recipe strictly (``yaml.safe_load``) and apply ``--set`` overrides."""
    if name_or_path is None:
        data, where = {}, "recipe"
    else:
        path = resolve_recipe_path(name_or_path)
        where = str(path)
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as e:
            mark = getattr(e, "problem_mark", None)
            at = f" at line {mark.line + 1}" if mark is not None else ""
            raise ConfigError(f"{path}: not valid YAML{at}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: a recipe must be a YAML mapping")
        if "name" not in data:
            data["name"] = path.stem
    try:
        return from_dict(Recipe, apply_overrides(data, overrides), "")
    except ConfigError as e:
        msg = str(e).lstrip(".: ")
        if overrides and not msg.startswith("--set"):
            try:  # the recipe alone is fine: the --set values are to blame, not the file
                from_dict(Recipe, apply_overrides(data, None), "")
            except ConfigError:
                pass
            else:
                section = msg.split(":", 1)[0].split(".", 1)[0]
                named = [o for o in overrides if o.split("=", 1)[0].strip().split(".", 1)[0] == section] or overrides
                raise ConfigError(f"--set {' '.join(named)}: {msg}") from None
        raise ConfigError(f"{where}: {msg}" if not msg.startswith(where) else msg) from None


def dump_recipe(recipe: Recipe, path: str | Path | None = None) -> str:
    """Resolved recipe as YAML text (``yaml.safe_dump``); also written to ``path`` when given."""
    text = yaml.safe_dump(to_dict(recipe), sort_keys=False)
    if path is not None:
        Path(path).write_text(text)
    return text


def list_recipes() -> list[tuple[str, str]]:
    """(name, first description line) of every recipe shipped in ``recipes/``."""
    out = []
    for p in sorted(RECIPE_DIR.glob("*.yaml")):
        try:
            d = yaml.safe_load(p.read_text()) or {}
            desc = str(d.get("description", "")).strip().splitlines()
        except yaml.YAMLError:
            desc = ["(invalid YAML)"]
        out.append((p.stem, desc[0] if desc else ""))
    return out


def replace(obj: Any, **changes: Any) -> Any:
    """``dataclasses.replace`` re-exported for frozen configs."""
    return dataclasses.replace(obj, **changes)
