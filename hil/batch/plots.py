"""Pictures and summary.md of a sweep: stabilised fraction and settling times over the swept keys.

One grid axis: line plots (fraction stabilised; median settling times with their 10-90 % spread over seeds and
draws). Two or more: heatmaps over the first two grid keys (the others pooled). Sampled keys without a grid:
scatter plots. summary.md embeds the PNGs and lists the worst runs.
"""
from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pyarrow as pa  # noqa: E402

from hil.rig.scenario import SCHEMA  # noqa: E402

WORST_ROWS = 10
SCHEMA_KEYS = {f"{s}.{k}" for s, keys in SCHEMA.items() for k in keys}
SETTLING = (("settling_time_phi_s", "phi"), ("settling_time_x_s", "x"))
_SUFFIX_UNITS = {"_s": "s", "_m": "m", "_n": "N", "_rad": "rad", "_cpr": "counts/rev", "rate": ""}


def unit_of(key: str) -> str:
    """The unit of a scenario key: from its help text's parentheses, else from its name's suffix."""
    section, _, k = key.partition(".")
    spec = SCHEMA.get(section, {}).get(k)
    found = re.search(r"\(([^()]*)\)\s*$", spec.help) if spec is not None else None
    if found and len(found.group(1)) <= 12:
        return found.group(1)
    if key == "bus.bitrate":
        return "bit/s"
    for suffix, unit in _SUFFIX_UNITS.items():
        if k.endswith(suffix):
            return unit
    return ""


def label(key: str) -> str:
    unit = unit_of(key)
    return f"{key} ({unit})" if unit else key


def _col(table: pa.Table, name: str) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in table.column(name).to_pylist()], dtype=float)


def _ok(table: pa.Table) -> np.ndarray:
    """Runs that completed (no error)."""
    return np.array([e is None for e in table.column("error").to_pylist()])


def _stable(table: pa.Table) -> np.ndarray:
    return np.array([bool(v) for v in table.column("stabilized").to_pylist()])


def write_report(out: Path, spec: Any, table: pa.Table) -> list[Path]:
    """The PNGs and summary.md of a finished sweep; returns the files written."""
    out = Path(out)
    grid = list(spec.grid)
    pictures: list[Path] = []
    if table.num_rows and len(grid) == 1:
        pictures = _lines(out, table, grid[0])
    elif table.num_rows and len(grid) >= 2:
        pictures = _heatmaps(out, table, grid[0], grid[1])
    elif table.num_rows and spec.sample:
        pictures = _scatter(out, table, [d.key for d in spec.sample])
    summary = out / "summary.md"
    summary.write_text(_summary(spec, table, pictures))
    return [*pictures, summary]


def _groups(table: pa.Table, key: str) -> tuple[list[Any], list[np.ndarray]]:
    values = table.column(key).to_pylist()
    levels = sorted(set(values))
    return levels, [np.array([v == level for v in values]) for level in levels]


def _positions(ax: Any, levels: list[Any]) -> np.ndarray:
    """x of each level: the value itself for numbers; for text values (a law, a firmware) evenly spaced ticks."""
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in levels):
        return np.array(levels, dtype=float)
    ax.set_xticks(range(len(levels)), [str(v) for v in levels])
    return np.arange(len(levels), dtype=float)


def _lines(out: Path, table: pa.Table, key: str) -> list[Path]:
    levels, masks = _groups(table, key)
    stable, ok = _stable(table), _ok(table)
    frac = [stable[m & ok].mean() if (m & ok).any() else np.nan for m in masks]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    x = _positions(ax, levels)
    ax.plot(x, frac, "o-")
    ax.set_xlabel(label(key))
    ax.set_ylabel("stabilised fraction (-)")
    ax.set_ylim(-0.05, 1.05)
    ax.set_title(f"stabilised fraction over {key} ({_per_point(masks)} runs per point)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    first = out / "stabilized.png"
    fig.savefig(first, dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    _positions(ax, levels)
    for column, name in SETTLING:
        ts = _col(table, column)
        med, lo, hi = [], [], []
        for m in masks:
            v = ts[m & stable & ~np.isnan(ts)]
            med.append(np.median(v) if v.size else np.nan)
            lo.append(np.percentile(v, 10) if v.size else np.nan)
            hi.append(np.percentile(v, 90) if v.size else np.nan)
        line, = ax.plot(x, med, "o-", label=f"{name}, median")
        ax.fill_between(x, lo, hi, color=line.get_color(), alpha=0.2, label=f"{name}, 10-90 %")
    if not np.isfinite(_col(table, "settling_time_phi_s")[stable]).any():
        ax.text(0.5, 0.5, "no stabilised run settled within its duration", transform=ax.transAxes,
                ha="center", va="center")
    ax.set_xlabel(label(key))
    ax.set_ylabel("settling time, 2 % band (s)")
    ax.set_title("settling times of the stabilised runs")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    second = out / "settling.png"
    fig.savefig(second, dpi=110)
    plt.close(fig)
    return [first, second]


def _per_point(masks: Sequence[np.ndarray]) -> str:
    counts = sorted({int(m.sum()) for m in masks})
    return str(counts[0]) if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"


def _heatmaps(out: Path, table: pa.Table, kx: str, ky: str) -> list[Path]:
    lx, mx = _groups(table, kx)
    ly, my = _groups(table, ky)
    stable, ok = _stable(table), _ok(table)
    ts = _col(table, "settling_time_phi_s")
    frac = np.full((len(ly), len(lx)), np.nan)
    settle = np.full_like(frac, np.nan)
    for i, a in enumerate(my):
        for j, b in enumerate(mx):
            m = a & b & ok
            if m.any():
                frac[i, j] = stable[m].mean()
            v = ts[a & b & stable & ~np.isnan(ts)]
            if v.size:
                settle[i, j] = np.median(v)
    others = [n for n in table.column_names if n in SCHEMA_KEYS and n not in (kx, ky)]
    pooled = f" (pooled over {', '.join(others)})" if others else ""
    files = []
    for name, data, cbar, cmap, fmt in (("stabilized_heatmap.png", frac, "stabilised fraction (-)", "RdYlGn", ".2f"),
                                        ("settling_heatmap.png", settle, "median settling time of phi (s)",
                                         "viridis", ".2f")):
        fig, ax = plt.subplots(figsize=(max(6.4, 1.2 + 0.9 * len(lx)), max(4.0, 1.2 + 0.6 * len(ly))))
        im = ax.imshow(data, origin="lower", aspect="auto", cmap=cmap,
                       vmin=0.0 if "fraction" in cbar else None, vmax=1.0 if "fraction" in cbar else None)
        ax.set_xticks(range(len(lx)), [f"{v:g}" if isinstance(v, float) else str(v) for v in lx], rotation=45)
        ax.set_yticks(range(len(ly)), [f"{v:g}" if isinstance(v, float) else str(v) for v in ly])
        for i in range(len(ly)):
            for j in range(len(lx)):
                if not math.isnan(data[i, j]):
                    ax.text(j, i, format(data[i, j], fmt), ha="center", va="center", fontsize=7)
        ax.set_xlabel(label(kx))
        ax.set_ylabel(label(ky))
        fig.colorbar(im, ax=ax, label=cbar)
        ax.set_title(cbar.split(" (")[0] + pooled, fontsize=9)
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        files.append(out / name)
    return files


def _scatter(out: Path, table: pa.Table, keys: list[str]) -> list[Path]:
    stable, ok = _stable(table), _ok(table)
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    x = _col(table, keys[0])
    never = np.zeros(table.num_rows, dtype=bool)
    if len(keys) == 1:  # a run that never settles is drawn at its end time
        y, ylabel = _col(table, "settling_time_phi_s"), "settling time of phi, 2 % band (s)"
        never = np.isnan(y) & ok
        y = np.where(never, _col(table, "sim_time_s"), y)
    else:
        y, ylabel = _col(table, keys[1]), label(keys[1])
    for mask, style in ((ok & stable & ~never, dict(c="tab:green", marker="o", label="stabilised")),
                        (ok & stable & never, dict(c="tab:olive", marker="^", label="stabilised, not settled (at run end)")),
                        (ok & ~stable, dict(c="tab:red", marker="x", label="not stabilised")),
                        (~ok, dict(c="k", marker="+", label="failed"))):
        if mask.any():
            ax.scatter(x[mask], y[mask], s=14, **style)
    ax.set_xlabel(label(keys[0]))
    ax.set_ylabel(ylabel)
    ax.set_title(f"{table.num_rows} sampled runs")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    path = out / "samples.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]


def worst_rows(table: pa.Table, n: int = WORST_ROWS) -> list[dict[str, Any]]:
    """Failed runs first, then the runs that did not stabilise, then the slowest to settle in phi."""
    def badness(r: dict[str, Any]) -> tuple:
        ts = r.get("settling_time_phi_s")
        return (r["error"] is None, bool(r.get("stabilized")), -(math.inf if ts is None else ts),
                -(r.get("final_abs_phi_rad") or 0.0), r["run"])
    return sorted(table.to_pylist(), key=badness)[:n]


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v).replace("|", "\\|")


def _summary(spec: Any, table: pa.Table, pictures: Sequence[Path]) -> str:
    rows = table.to_pylist()
    n = len(rows)
    failed = sum(r["error"] is not None for r in rows)
    stable = sum(bool(r.get("stabilized")) for r in rows)
    lines = [f"# Sweep: {spec.source}", "",
             f"{n} runs ({', '.join(spec.swept) or 'no swept key'}; seeds "
             f"{list(spec.seeds) if isinstance(spec.seeds, tuple) else spec.seeds}): "
             f"{stable} stabilised, {n - stable - failed} not, {failed} failed. "
             f"Base scenario: {spec.scenario or 'the defaults'}; every run lockstep; "
             f"results in results.parquet and results.csv.", ""]
    for p in pictures:
        lines += [f"![{p.stem}]({p.name})", ""]
    cols = ["run", *spec.swept, "seed", "stabilized", "settling_time_phi_s", "settling_time_x_s",
            "final_abs_phi_rad", "error"]
    lines += [f"## Worst cases ({min(WORST_ROWS, n)} of {n})", "",
              "| " + " | ".join(label(c) if c in SCHEMA_KEYS else c for c in cols) + " |",
              "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(_fmt(r.get(c)) for c in cols) + " |" for r in worst_rows(table)]
    return "\n".join(lines) + "\n"
