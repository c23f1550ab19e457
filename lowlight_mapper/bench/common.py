"""Benchmark tables: machine stamp, markdown and JSON output, peak memory of child runs."""

from __future__ import annotations

import datetime as _dt
import json
import os
import platform
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..run import peak_rss_mib  # noqa: F401 - the benchmark tables' memory column (defined with the run accounting)


def machine_info() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        mem_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    except (ValueError, OSError):
        mem_gib = float("nan")
    return {"cores": os.cpu_count(), "cpu": cpu, "memory_gib": round(mem_gib, 1), "python": platform.python_version(),
            "platform": platform.platform()}


def stamp(command: str | None = None) -> dict:
    return {"date": _dt.datetime.now().strftime("%Y-%m-%d %H:%M"), "machine": machine_info(),
            "command": command or " ".join(["lowlight-mapper"] + sys.argv[1:])}


@dataclass
class Table:
    """One benchmark table: a title, column names, rows (lists of values) and notes."""

    title: str
    columns: list[str]
    rows: list[list[Any]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def add(self, *values: Any) -> None:
        self.rows.append(list(values))

    @staticmethod
    def _fmt(v: Any) -> str:
        if v is None:
            return "–"
        if isinstance(v, float):
            if v != v:
                return "–"
            a = abs(v)
            return f"{v:.4f}" if a < 0.01 else (f"{v:.3f}" if a < 10 else (f"{v:.1f}" if a < 1000 else f"{v:.0f}"))
        return str(v)

    def markdown(self) -> str:
        lines = [f"### {self.title}", "", "| " + " | ".join(self.columns) + " |",
                 "|" + "|".join("---" for _ in self.columns) + "|"]
        for r in self.rows:
            lines.append("| " + " | ".join(self._fmt(v) for v in r) + " |")
        for n in self.notes:
            lines.append("")
            lines.append(n)
        return "\n".join(lines) + "\n"

    def to_json(self) -> dict:
        return {"title": self.title, "columns": self.columns, "rows": self.rows, "notes": self.notes}


def write_tables(tables: list[Table], out_dir: str | Path, name: str, command: str | None = None) -> tuple[Path, Path]:
    """Write ``NAME.md`` and ``NAME.json`` stamped with date, machine and command; returns both paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    st = stamp(command)
    m = st["machine"]
    header = (f"_{st['date']} · {m['cores']} cores, {m['cpu']}, {m['memory_gib']} GiB · "
              f"command: `{st['command']}`_\n\n")
    md = header + "\n".join(t.markdown() for t in tables)
    md_path = out_dir / f"{name}.md"
    js_path = out_dir / f"{name}.json"
    md_path.write_text(md)
    js_path.write_text(json.dumps({"stamp": st, "tables": [t.to_json() for t in tables]}, indent=2, default=str))
    return md_path, js_path
