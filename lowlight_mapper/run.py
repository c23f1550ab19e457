"""Run directories: numbered stage folders, a manifest, computed cache keys, atomic outputs.

Layout of a run directory ``RUN/``::

    RUN/manifest.json          stage -> cache key, version, timing, status
    RUN/recipe.yaml            the resolved recipe (yaml.safe_dump)
    RUN/log.txt                the log of every invocation
    RUN/10_enhance/ ...        one folder per stage, holding a .stage.json with its key

A stage's cache key is the SHA-256 of its name, its code version, its resolved config and the
digests of its inputs (the recording's digest, the keys of the stages it reads). Same key and the
folder complete: the stage is skipped. A changed parameter changes that stage's key, and through
the input digests the keys of every stage after it. Outputs are written into a temporary folder
``RUN/.NAME.tmp-PID`` and renamed into place only when the stage function returned, so a killed
run never leaves a half-written folder that looks complete. The input recording is only read.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

log = logging.getLogger(__name__)

STAGE_FILE = ".stage.json"


def _json_default(o: Any) -> Any:
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_json_default)


def digest_path(path: str | Path, chunk: int = 1 << 20) -> str:
    """Content digest of a file or folder, cheap on large recordings.

    Files up to 8 MiB are hashed whole; larger ones by size plus their first, middle and last MiB.
    Folders hash the sorted relative names and sizes of every file plus the content of files up to
    64 KiB (indexes, calibration, poses) — an edited calibration or a changed frame count changes
    the digest, re-encoding every image to the same size does not.
    """
    path = Path(path)
    h = hashlib.sha256()
    if path.is_file():
        size = path.stat().st_size
        h.update(f"file:{size}".encode())
        with open(path, "rb") as f:
            if size <= 8 * chunk:
                h.update(f.read())
            else:
                for off in (0, size // 2, size - chunk):
                    f.seek(off)
                    h.update(f.read(chunk))
        return h.hexdigest()
    if path.is_dir():
        for p in sorted(path.rglob("*")):
            if not p.is_file():
                continue
            rel = p.relative_to(path).as_posix()
            size = p.stat().st_size
            h.update(f"{rel}:{size};".encode())
            if size <= 65536:
                h.update(p.read_bytes())
        return h.hexdigest()
    raise FileNotFoundError(path)


def atomic_write_text(path: str | Path, text: str) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def atomic_write_json(path: str | Path, obj: Any) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


@dataclass
class StageResult:
    name: str
    path: Path
    key: str
    skipped: bool
    seconds: float
    outputs: dict
    cpu_seconds: float = 0.0  # CPU time of the process while the stage ran (all threads)
    #: when it ran in this process: (start, end) of ``time.perf_counter()`` and of ``time.process_time()``
    #: (stages that ran concurrently overlap; the pipeline's real-time figure is the span, not the sum)
    span: tuple[float, float] | None = None
    cpu_span: tuple[float, float] | None = None


class RunDir:
    """A run directory with cached, atomically written stages."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.manifest_path = self.root / "manifest.json"
        self._mlock = threading.RLock()  # two stages may run at once (threads): one manifest writer at a time
        self._clean_stale_tmp()

    # ---- manifest ----------------------------------------------------------------------------
    def manifest(self) -> dict:
        if self.manifest_path.is_file():
            try:
                return json.loads(self.manifest_path.read_text())
            except json.JSONDecodeError:
                log.warning("%s: unreadable manifest, starting a new one", self.manifest_path)
        return {"stages": {}}

    def _update_manifest(self, name: str, entry: dict) -> None:
        with self._mlock:
            m = self.manifest()
            m.setdefault("stages", {})[name] = entry
            atomic_write_json(self.manifest_path, m)

    def set_meta(self, **kv: Any) -> None:
        with self._mlock:
            m = self.manifest()
            m.setdefault("meta", {}).update(kv)
            atomic_write_json(self.manifest_path, m)

    def mark_stage(self, name: str, status: str, **kv: Any) -> None:
        """Record a stage that was not run (e.g. ``not applicable: no ground truth``) in the manifest."""
        self._update_manifest(name, {"status": status, **kv})

    def _clean_stale_tmp(self, locked: bool = False) -> None:
        """Remove temporary folders of interrupted runs (of dead processes; every one when ``locked``)."""
        stale = sorted(self.root.glob(".*.tmp-*")) + sorted(self.root.glob(".*.old-*"))
        for p in stale:
            try:
                pid = int(p.name.rsplit("-", 1)[1])
            except ValueError:
                pid = -1
            if not locked and pid > 0 and pid != os.getpid() and pid_alive(pid):
                continue
            if ".old-" in p.name:
                # killed between moving the old folder aside and moving the new one in
                final = self.root / p.name[1:].rsplit(".old-", 1)[0]
                if not final.exists() and (p / STAGE_FILE).is_file():
                    log.info("restoring %s from an interrupted swap", final.name)
                    os.replace(p, final)
                    continue
            log.info("removing half-written %s from an interrupted run", p.name)
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)

    # ---- exclusive use ------------------------------------------------------------------------
    @contextlib.contextmanager
    def lock(self) -> Iterator["RunDir"]:
        """Hold ``RUN/.lock`` (``flock``) so two runs never write one run directory at once.

        Raises :class:`~lowlight_mapper.errors.StageError` when another live process holds it.
        The lock goes with the process, so a killed run leaves nothing to clean up.
        """
        import fcntl

        from .errors import StageError

        fh = open(self.root / ".lock", "a+")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.close()
            raise StageError(f"{self.root}: another run is using this run directory") from None
        try:
            self._clean_stale_tmp(locked=True)
            yield self
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)
            fh.close()

    @staticmethod
    def locked_by_another(root: str | Path) -> bool:
        """Whether another live process holds ``root/.lock`` now (a probe: nothing is created or kept)."""
        import fcntl

        path = Path(root) / ".lock"
        if not path.is_file():
            return False
        with open(path, "a+") as fh:
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return True
            fcntl.flock(fh, fcntl.LOCK_UN)
        return False

    # ---- stages ------------------------------------------------------------------------------
    @staticmethod
    def stage_key(name: str, version: int | str, config: Any, inputs: dict[str, str]) -> str:
        payload = canonical_json({"stage": name, "version": str(version), "config": config, "inputs": inputs})
        return hashlib.sha256(payload.encode()).hexdigest()[:20]

    def stage_dir(self, name: str) -> Path:
        return self.root / name

    def completed_key(self, name: str) -> str | None:
        f = self.stage_dir(name) / STAGE_FILE
        if not f.is_file():
            return None
        try:
            return json.loads(f.read_text()).get("key")
        except json.JSONDecodeError:
            return None

    def explain(self, name: str, version: int | str, config: Any, inputs: dict[str, str],
                force: bool = False) -> tuple[str, str]:
        """``("up to date" | "will run", why)`` for a stage, without running it (``--dry-run``)."""
        key = self.stage_key(name, version, config, inputs)
        f = self.stage_dir(name) / STAGE_FILE
        if not f.is_file():
            return "will run", "not run yet"
        try:
            old = json.loads(f.read_text())
        except json.JSONDecodeError:
            return "will run", "unreadable .stage.json"
        if old.get("key") == key:
            return ("will run", "forced") if force else ("up to date", "")
        why = []
        if str(old.get("version")) != str(version):
            why.append(f"code version {old.get('version')} -> {version}")
        a = dict(_flat(json.loads(canonical_json(old.get("config", {})))))
        b = dict(_flat(json.loads(canonical_json(config))))
        for k in sorted(set(a) | set(b)):
            if a.get(k) != b.get(k):
                why.append(f"{k}: {a.get(k)!r} -> {b.get(k)!r}")
        for k in sorted(set(old.get("inputs", {})) | set(inputs)):
            if old.get("inputs", {}).get(k) != inputs.get(k):
                why.append(f"input {k} changed")
        return "will run", "; ".join(why) or "key changed"

    def run_stage(
        self,
        name: str,
        version: int | str,
        config: Any,
        inputs: dict[str, str],
        fn: Callable[[Path], dict | None],
        force: bool = False,
        extra: dict | None = None,
    ) -> StageResult:
        """Run ``fn(tmp_dir) -> outputs`` unless a complete folder with the same key exists.

        ``outputs`` (a JSON-able dict the function returns: numbers, file names) is stored in the
        stage's ``.stage.json`` and returned again when the stage is skipped. ``extra``: more entries
        for ``.stage.json`` and the manifest (not part of the key), e.g. ``overlapped_with``.

        Thread-safe for different stages of one run directory (the pipeline overlaps two stages).
        """
        key = self.stage_key(name, version, config, inputs)
        final = self.stage_dir(name)
        if not force and self.completed_key(name) == key:
            info = json.loads((final / STAGE_FILE).read_text())
            log.info("stage %s: up to date (key %s), skipped", name, key)
            return StageResult(name, final, key, True, 0.0, info.get("outputs", {}))
        tmp = self.root / f".{name}.tmp-{os.getpid()}"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        log.info("stage %s: running (key %s)", name, key)
        t0 = time.perf_counter()
        c0 = time.process_time()  # CPU time of every thread of this process (honest under a shared machine's load)
        started = time.strftime("%Y-%m-%dT%H:%M:%S")
        extra = dict(extra or {})
        self._update_manifest(name, {"key": key, "version": str(version), "status": "running", "started": started,
                                     **extra})
        try:
            outputs = fn(tmp) or {}
        except BaseException as e:
            shutil.rmtree(tmp, ignore_errors=True)
            self._update_manifest(name, {"key": key, "version": str(version), "status": "failed", "started": started,
                                         "error": f"{type(e).__name__}: {e}"[:500], **extra})
            raise
        t1, c1 = time.perf_counter(), time.process_time()
        seconds = t1 - t0
        cpu_seconds = c1 - c0
        info = {"stage": name, "key": key, "version": str(version), "inputs": inputs, "config": config,
                "seconds": round(seconds, 3), "cpu_seconds": round(cpu_seconds, 3),
                "load_avg_1min": _load_avg(), "peak_rss_mib": round(peak_rss_mib(), 1),
                "finished": time.strftime("%Y-%m-%dT%H:%M:%S"), **extra,
                "outputs": outputs}
        (tmp / STAGE_FILE).write_text(json.dumps(info, indent=2, default=_json_default))
        # swap into place: old folder aside, new folder in, old folder removed
        trash = None
        if final.exists():
            trash = self.root / f".{name}.old-{os.getpid()}"
            if trash.exists():
                shutil.rmtree(trash)
            os.replace(final, trash)
        os.replace(tmp, final)
        if trash is not None:
            shutil.rmtree(trash, ignore_errors=True)
        self._update_manifest(name, {"key": key, "version": str(version), "status": "done", "started": started,
                                     "seconds": round(seconds, 3), "cpu_seconds": round(cpu_seconds, 3),
                                     "peak_rss_mib": info["peak_rss_mib"], **extra})
        log.info("stage %s: done in %.1f s (CPU %.1f s%s; process peak %.0f MiB)", name, seconds, cpu_seconds,
                 f" of the process, shared with {extra['overlapped_with']}" if extra.get("overlapped_with") else "",
                 info["peak_rss_mib"])
        return StageResult(name, final, key, False, seconds, outputs, cpu_seconds, (t0, t1), (c0, c1))


def peak_rss_mib() -> float:
    """Peak resident memory of this process so far, MiB.

    Linux: ``VmHWM`` of ``/proc/self/status`` (the high-water mark of this process's own memory map,
    new at ``exec``). ``ru_maxrss`` survives ``fork`` + ``exec``, so a benchmark child started from a
    600 MiB parent reported at least 600 MiB whatever it used (session 7); it stays the fallback elsewhere
    (KiB on Linux).
    """
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    try:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    except (ImportError, OSError):  # no resource module (Windows)
        return float("nan")


def _load_avg() -> float | None:
    """1-minute load average (how busy the machine was: timings on a shared machine need it)."""
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def _flat(d: Any, prefix: str = "") -> list[tuple[str, Any]]:
    if isinstance(d, dict):
        out = []
        for k, v in d.items():
            out += _flat(v, f"{prefix}.{k}" if prefix else str(k))
        return out
    return [(prefix, d)]


def pid_alive(pid: int) -> bool:
    """Whether a process with this id exists (one of another user counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
