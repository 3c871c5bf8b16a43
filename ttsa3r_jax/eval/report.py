"""Evaluation reports: results.csv, results.md (paper-style table), per_sequence.csv, run_info.json, long.png.

Everything is written into a temporary sibling folder that is renamed onto the output folder at the end,
so an interrupted run never leaves a half-written report.  The header of results.md and run_info.json
record the protocol choices, checkpoint sha256, software versions, device and throughput.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import platform
import shutil
import sys
import tempfile
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from .. import provenance
from .common import EvalResult

# Which way is better, for the arrows of the markdown header.
LOWER_IS_BETTER = {
    "Abs Rel",
    "Sq Rel",
    "RMSE",
    "Log RMSE",
    "ate",
    "rpe_trans",
    "rpe_rot",
    "acc",
    "acc_med",
    "comp",
    "comp_med",
}
SETTING_COLS = ("setting", "update", "tau", "reset_every")
TITLES = {
    "video_depth": "Video depth",
    "monodepth": "Single-image depth",
    "pose": "Camera pose",
    "recon": "3D reconstruction",
    "long": "Long sequences",
}


def device_info() -> list[str]:
    """`jax.devices()` as strings (platform, kind)."""
    return provenance.device_info()["devices"]


def build_run_info(result: EvalResult, checkpoint: str, sha256: str, command: Sequence[str] | None = None) -> dict:
    """The full record written to run_info.json (and summarised in the results.md header)."""
    return {
        "task": result.task,
        "dataset": result.dataset,
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "command": list(command) if command is not None else sys.argv,
        "checkpoint": str(checkpoint),
        "checkpoint_sha256": sha256,
        "protocol": result.protocol,
        "timing": result.timing,
        "software": provenance.software_versions(),
        "devices": device_info(),
        "platform": platform.platform(),
    }


# ------------------------------------------------------------------------------------------- formatting
def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def _fmt(v, digits: int = 4) -> str:
    if v is None or v == "":
        return ""
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if _is_number(v):
        if isinstance(v, (int, np.integer)):
            return str(int(v))
        if math.isnan(v):
            return "NaN"
        return f"{float(v):.{digits}f}"
    return str(v)


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def _json_safe(o):
    """NaN/inf -> None so run_info.json stays strict JSON."""
    if isinstance(o, dict):
        return {str(k): _json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_json_safe(v) for v in o]
    if isinstance(o, (float, np.floating)) and not math.isfinite(float(o)):
        return None
    return o


def _csv_value(v):
    if isinstance(v, (np.floating, float)) and not isinstance(v, bool):
        return repr(float(v))  # full precision, 'nan' for NaN
    if isinstance(v, (list, tuple)):
        return " ".join(map(str, v))
    return v


def write_csv(path: Path, rows: list[dict]) -> None:
    """Rows as CSV with the union of their keys (first-seen order); floats at full precision."""
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: _csv_value(r.get(k, "")) for k in cols})


def _header_name(key: str) -> str:
    arrow = "↓" if key in LOWER_IS_BETTER else "↑"
    return f"{key} {arrow}"


def markdown_table(header: list[str], body: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return "\n".join(lines)


def results_tables(result: EvalResult) -> str:
    """The paper-style table(s): one row per setting, metric columns; `long`: one table per primary metric."""
    if result.task != "long":
        extra = [c for c in ("num_sequences", "num_frames", "skipped") if any(c in r for r in result.rows)]
        header = ["Method"] + [_header_name(k) for k in result.metric_keys] + extra
        body = [
            [r["setting"]] + [_fmt(r.get(k)) for k in result.metric_keys] + [_fmt(r.get(c)) for c in extra]
            for r in result.rows
        ]
        text = markdown_table(header, body)
        notes = [f"- {r['setting']}: {r['note']}" for r in result.rows if r.get("note")]
        return text + ("\n\n" + "\n".join(notes) if notes else "")
    parts = []
    settings = list(dict.fromkeys(r["setting"] for r in result.rows))
    for key in result.primary:
        header = ["Method"] + [f"L={L}" for L in result.lengths]
        body = []
        for s in settings:
            by_len = {r["length"]: r for r in result.rows if r["setting"] == s}
            body.append([s] + [_fmt(by_len.get(L, {}).get(key)) for L in result.lengths])
        parts.append(f"### {_header_name(key)} vs sequence length\n\n" + markdown_table(header, body))
    notes = [f"- {r['setting']} L={r['length']}: {r['note']}" for r in result.rows if r.get("note")]
    return "\n\n".join(parts) + ("\n\n" + "\n".join(notes) if notes else "")


def markdown_report(result: EvalResult, info: dict) -> str:
    """results.md: a header with every protocol choice and the run context, then the table(s)."""
    t = info["timing"]
    lines = [f"# {TITLES.get(result.task, result.task)}: {result.dataset}", ""]
    lines.append(f"- checkpoint: `{info['checkpoint']}` (sha256 `{info['checkpoint_sha256']}`)")
    lines.append("- devices: " + ", ".join(info["devices"]))
    sw = info["software"]
    lines.append(
        "- software: "
        + ", ".join(f"{k} {v}" for k, v in sw.items() if v is not None)
        + "; absent: "
        + (", ".join(k for k, v in sw.items() if v is None) or "none")
    )
    lines.append(
        f"- throughput: {_fmt(t.get('fps'), 2)} frames/s over {t.get('frames')} frames "
        f"({_fmt(t.get('setting_fps'), 2)} setting-frames/s; first call, compilation included, "
        f"{_fmt(t.get('first_call_seconds'), 2)} s; after it {_fmt(t.get('fps_after_first_call'), 2)} "
        "frames/s)"
    )
    lines.append(f"- created: {info['created_utc']}")
    lines += ["", "## Protocol", ""]
    for k, v in result.protocol.items():
        if isinstance(v, (list, tuple)):
            v = ", ".join(map(str, v))
        lines.append(f"- {k}: {v}")
    lines += ["", "## Results", "", results_tables(result), ""]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------ plot
def plot_long(result: EvalResult, path: Path) -> None:
    """Error vs sequence length, one line per setting, one panel per primary metric (Agg canvas, no pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    keys = result.primary or result.metric_keys[:1]
    fig = Figure(figsize=(4.2 * len(keys), 3.4), dpi=110)
    FigureCanvasAgg(fig)
    settings = list(dict.fromkeys(r["setting"] for r in result.rows))
    for j, key in enumerate(keys):
        ax = fig.add_subplot(1, len(keys), j + 1)
        for s in settings:
            pts = sorted((r["length"], r.get(key, float("nan"))) for r in result.rows if r["setting"] == s)
            xs, ys = zip(*pts)
            style = "--" if "reset@" in s else "-"
            ax.plot(xs, ys, style, marker="o", markersize=3, label=s)
        if len(result.lengths) <= 13:
            ax.set_xticks(result.lengths)
        ax.set_xlabel("sequence length (frames)")
        ax.set_ylabel(_header_name(key))
        ax.set_title(f"{result.dataset}: {key}")
        ax.grid(alpha=0.3)
    fig.axes[0].legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    path.write_bytes(buf.getvalue())


# ----------------------------------------------------------------------------------------------- write
def check_out_dir(out_dir) -> None:
    """Refuse to replace anything but an earlier report: an existing non-empty folder needs run_info.json."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"output path {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / "run_info.json").is_file():
        raise FileExistsError(
            f"output folder {out} is not empty and holds no earlier report (run_info.json); choose another --out"
        )


def dump_staging(out_dir) -> Path:
    """A hidden sibling folder of ``out_dir`` for the prediction dumps, moved into the report by `write_report`."""
    out = Path(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{out.name}.dump-", dir=out.parent))


def write_report(result: EvalResult, out_dir, info: dict, extra: dict | None = None) -> Path:
    """Write every report file into `out_dir` atomically (temp sibling folder, then rename); returns out_dir.

    ``extra``: {sub-folder name: existing folder} moved into the report (the prediction dumps) before the rename.
    """
    out = Path(out_dir)
    check_out_dir(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        for name, folder in (extra or {}).items():
            os.replace(folder, tmp / name)
            os.chmod(tmp / name, 0o755)
        write_csv(tmp / "results.csv", result.rows)
        write_csv(tmp / "per_sequence.csv", result.per_sequence)
        (tmp / "results.md").write_text(markdown_report(result, info), encoding="utf-8")
        (tmp / "run_info.json").write_text(
            json.dumps(_json_safe(info), indent=2, default=_json_default, ensure_ascii=False, allow_nan=False),
            encoding="utf-8",
        )
        if result.task == "long":
            plot_long(result, tmp / "long.png")
        os.chmod(tmp, 0o755)
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
            os.replace(out, old / out.name)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
