"""The calibration report: one self-contained HTML file, figures inline.

Input is a *run record* (a JSON-able dict; ``edgecomp demo`` writes one as
``run.json``, and ``edgecomp report`` can also assemble one from a CAL.json and
a planner session). Every section is optional: a missing section is listed as
"not in this run", never an error.

Run record keys (all lengths mm, angles deg, as in files):

``title``, ``robot``, ``created``
``accuracy``: ``{"stages": {stage: {"err_xyz_mm": (n, 3), "p_mm": (n, 3)}}, "order": [stage, ...]}``
    per-point position errors (reached − desired) of each stage on the same
    held-out targets, e.g. nominal / geometric / compensated.
``calibration``: the content of CAL.json (docs/calibration-file.md).
``plan``: a planner session (``trainer/planner.py``): ``history`` rows with
    ``n``, ``sigma_max_mm``, ``sigma_spread_mm`` (and ``true_mean_mm``,
    ``true_max_mm``), optionally ``map``: ``{"x_deg", "y_deg", "sigma_mm", "joints": [i, j],
    "measured_deg": (m, 2)}``.
``learning_curves``: ``{name: {"x": [...], "series": {label: [...]}, "xlabel", "ylabel", "log": bool}}``.
``imu``: ``{"t_s": (n,), "est_mm": (n, 3), "true_mm": (n, 3)}``.
``daemon``: counters ``{name: value}`` of the replay / run.
``tables``: ``{title: {"columns": [...], "rows": [[...], ...]}}`` extra tables.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from pathlib import Path

import numpy as np

__all__ = ["render_report", "write_report", "FIGURE_MARK"]

#: every inline figure carries this class; the page's script counts the drawn ones
FIGURE_MARK = "ec-figure"

_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:2em auto;max-width:1100px;color:#222;padding:0 1em}
h1{font-size:1.6em;margin-bottom:.2em} h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:2em}
table{border-collapse:collapse;margin:.8em 0;font-size:.92em} th,td{border:1px solid #ddd;padding:.25em .6em;text-align:right}
th{background:#f4f4f4} td.l,th.l{text-align:left} .muted{color:#777} .bad{color:#b00} .ok{color:#070}
img.ec-figure{max-width:100%;display:block;margin:.5em 0} .grid{display:flex;flex-wrap:wrap;gap:1em}
code{background:#f4f4f4;padding:0 .2em}
"""

# counts the figures that decoded and drew (naturalWidth > 0): a headless browser reads it back
_SCRIPT = """
window.addEventListener('load', function () {
  var imgs = document.querySelectorAll('img.%s');
  var drawn = 0;
  imgs.forEach(function (im) { if (im.complete && im.naturalWidth > 0) drawn++; });
  document.body.setAttribute('data-figures', String(imgs.length));
  document.body.setAttribute('data-figures-drawn', String(drawn));
});
""" % FIGURE_MARK


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _img(fig, alt: str) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=96, bbox_inches="tight")
    _plt().close(fig)
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    return f'<img class="{FIGURE_MARK}" alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def _esc(x) -> str:
    return html.escape(str(x))


def _num(v, nd=4) -> str:
    if v is None:
        return "–"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    try:
        f = float(v)
    except (TypeError, ValueError):
        return _esc(v)
    if not math.isfinite(f):
        return _esc(f)
    return f"{f:.{nd}f}"


def _table(columns, rows, left=1) -> str:
    head = "".join(f'<th class="{"l" if i < left else ""}">{_esc(c)}</th>' for i, c in enumerate(columns))
    body = []
    for r in rows:
        cells = "".join(
            f'<td class="{"l" if i < left else ""}">{c if isinstance(c, str) and c.startswith("<") else (_esc(c) if isinstance(c, str) else _num(c))}</td>'
            for i, c in enumerate(r)
        )
        body.append(f"<tr>{cells}</tr>")
    return f"<table><thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table>"


def _stats(e: np.ndarray) -> tuple:
    n = np.linalg.norm(e, axis=1)
    return len(n), float(n.mean()), float(np.sqrt((n**2).mean())), float(np.percentile(n, 95)), float(n.max())


# ---------------------------------------------------------------------------
# sections
# ---------------------------------------------------------------------------


def _accuracy(acc: dict) -> str:
    plt = _plt()
    stages = acc.get("stages", {})
    order = [s for s in acc.get("order", list(stages)) if s in stages]
    if not order:
        return '<p class="muted">No accuracy data in this run.</p>'
    E = {s: np.asarray(stages[s]["err_xyz_mm"], dtype=float).reshape(-1, 3) for s in order}
    rows = [(s, *_stats(E[s])) for s in order]
    out = [_table(["stage", "n", "mean [mm]", "rms [mm]", "p95 [mm]", "max [mm]"], rows)]
    first = E[order[0]]
    last = E[order[-1]]
    if len(order) > 1:
        red = 100 * (1 - np.linalg.norm(last, axis=1).mean() / max(np.linalg.norm(first, axis=1).mean(), 1e-300))
        out.append(f"<p>Mean position error {order[0]} → {order[-1]}: <b>{red:.1f} % lower</b>.</p>")

    # histograms
    fig, ax = plt.subplots(figsize=(7, 3.4))
    hi = max(float(np.linalg.norm(E[s], axis=1).max()) for s in order)
    bins = np.linspace(0, hi * 1.02 + 1e-12, 40)
    for s in order:
        ax.hist(np.linalg.norm(E[s], axis=1), bins=bins, alpha=0.55, label=s)
    ax.set_xlabel("3D position error [mm]")
    ax.set_ylabel("targets")
    ax.legend()
    ax.set_title("Error histogram, before / after")
    out.append(_img(fig, "error histogram"))

    # per axis
    fig, axes = plt.subplots(1, 3, figsize=(9, 3.0), sharey=True)
    for k, (axn, a) in enumerate(zip("xyz", axes)):
        a.boxplot([E[s][:, k] for s in order], showfliers=True)
        a.set_xticks(range(1, len(order) + 1), order, rotation=20)
        a.set_title(f"{axn} error [mm]")
        a.axhline(0, color="k", lw=0.5)
    fig.suptitle("Per-axis errors", y=1.04)
    out.append(_img(fig, "per-axis errors"))

    # over the workspace
    P = stages[order[0]].get("p_mm")
    if P is not None:
        P = np.asarray(P, dtype=float).reshape(-1, 3)
        show = [order[0], order[-1]] if len(order) > 1 else order
        fig, axes = plt.subplots(1, len(show), figsize=(4.6 * len(show), 3.8), squeeze=False)
        vmax = float(np.linalg.norm(E[show[0]], axis=1).max())
        for a, s in zip(axes[0], show):
            sc = a.scatter(P[:, 0], P[:, 1], c=np.linalg.norm(E[s], axis=1), s=14, cmap="viridis", vmin=0, vmax=vmax)
            a.set_title(s)
            a.set_xlabel("x [mm]")
            a.set_ylabel("y [mm]")
            a.set_aspect("equal", adjustable="datalim")
        fig.colorbar(sc, ax=axes[0].tolist(), label="error [mm]")
        fig.suptitle("Position error over the workspace (targets seen from above)")
        out.append(_img(fig, "error over the workspace"))
    return "\n".join(out)


def _calibration(cal: dict) -> str:
    out = []
    params = cal.get("parameters", [])
    ident = [p for p in params if p.get("status") == "identified"]
    other = [p for p in params if p.get("status") != "identified"]
    fit = cal.get("fit", {})
    idf = cal.get("identifiability", {})
    verdict = idf.get("verdict") or (
        f"{len(ident)} parameters identified, {len(other)} fixed at nominal "
        f"(condition number of the scaled Jacobian {_num(cal.get('condition_number', idf.get('condition_number')), 1)}; "
        "well conditioned below ~100)"
    )
    out.append(f"<p><b>Identifiability:</b> {_esc(verdict)}</p>")
    if ident:
        rows = [(p["name"], p.get("unit", ""), p.get("nominal"), p.get("value"), p.get("delta"), p.get("std")) for p in ident]
        out.append(_table(["parameter", "unit", "nominal", "identified", "delta", "std"], rows, left=2))
        try:
            plt = _plt()
            fig, ax = plt.subplots(figsize=(max(6, 0.28 * len(ident)), 3.2))
            d = np.array([float(p.get("delta") or 0) for p in ident])
            s = np.array([float(p.get("std") or 0) for p in ident])
            z = np.divide(d, s, out=np.zeros_like(d), where=s > 0)
            ax.bar(range(len(ident)), np.abs(z), color=["#3a7" if abs(v) > 3 else "#aaa" for v in z])
            ax.set_xticks(range(len(ident)), [p["name"] for p in ident], rotation=90, fontsize=7)
            ax.axhline(3, color="r", lw=0.8, ls="--")
            ax.set_ylabel("|delta| / std")
            ax.set_title("Identified deviations from nominal, in standard deviations")
            out.append(_img(fig, "parameter significance"))
        except (TypeError, ValueError):
            pass
    if other:
        out.append("<p>Not identified (kept at nominal):</p>")
        out.append(_table(["parameter", "reason"], [(p["name"], p.get("reason", "")) for p in other], left=2))
    stages = [(k, v) for k, v in (("fit nominal", fit.get("nominal")), ("fit geometric", fit.get("geometric"))) if v]
    stages += [(f"holdout {k}", v) for k, v in (cal.get("holdout") or {}).items()]
    if stages:
        out.append(_table(["stage", "n", "mean [mm]", "rms [mm]", "max [mm]"],
                          [(k, v.get("n"), v.get("mean_mm"), v.get("rms_mm"), v.get("max_mm")) for k, v in stages]))
    return "\n".join(out)


def _plan(plan: dict) -> str:
    plt = _plt()
    out = []
    hist = plan.get("history", [])
    if hist:
        n = [h["n"] for h in hist]
        fig, ax = plt.subplots(figsize=(7, 3.4))
        ax.plot(n, [h["sigma_max_mm"] for h in hist], "o-", label="σ max over S")
        ax.plot(n, [h["sigma_spread_mm"] for h in hist], "s-", label="σ spread (std over S)")
        if all("true_mean_mm" in h for h in hist):
            ax.plot(n, [h["true_mean_mm"] for h in hist], "^--", label="TRUE mean error")
            ax.plot(n, [h["true_max_mm"] for h in hist], "v--", label="TRUE max error")
        stop = plan.get("stopped_at")
        if stop is not None:
            ax.axvline(stop, color="k", ls=":", label=f"stopped at {stop}")
        ax.set_xlabel("measurements")
        ax.set_ylabel("mm")
        ax.set_yscale("log")
        ax.legend(fontsize=8)
        ax.set_title("Active learning: uncertainty and stopping curve")
        out.append(_img(fig, "active learning stopping curve"))
        cols = ["n", "σ max [mm]", "σ spread [mm]"] + (["TRUE mean [mm]", "TRUE max [mm]"] if all("true_mean_mm" in h for h in hist) else [])
        rows = [[h["n"], h["sigma_max_mm"], h["sigma_spread_mm"]] + ([h["true_mean_mm"], h["true_max_mm"]] if len(cols) > 3 else []) for h in hist]
        out.append(_table(cols, rows))
    maps = plan.get("maps") or ([plan["map"]] if plan.get("map") else [])
    if maps:
        fig, axes = plt.subplots(1, len(maps), figsize=(4.6 * len(maps), 3.8), squeeze=False)
        for a, m in zip(axes[0], maps):
            x, y, s = (np.asarray(m[k], dtype=float) for k in ("x_deg", "y_deg", "sigma_mm"))
            if s.ndim == 2:
                im = a.pcolormesh(x, y, s, shading="auto", cmap="magma")
            else:
                im = a.scatter(x, y, c=s, s=10, cmap="magma")
            if m.get("measured_deg") is not None:
                md = np.asarray(m["measured_deg"], dtype=float).reshape(-1, 2)
                a.plot(md[:, 0], md[:, 1], "c+", ms=8, label="measured")
                a.legend(fontsize=7)
            i, j = m.get("joints", [0, 1])
            a.set_xlabel(f"q{i + 1} [deg]")
            a.set_ylabel(f"q{j + 1} [deg]")
            a.set_title(m.get("title", "predicted σ [mm]"))
            fig.colorbar(im, ax=a, label="σ [mm]")
        out.append(_img(fig, "uncertainty map"))
    return "\n".join(out) or '<p class="muted">No planner data in this run.</p>'


def _curves(curves: dict) -> str:
    plt = _plt()
    out = []
    for name, c in curves.items():
        fig, ax = plt.subplots(figsize=(6, 3.2))
        x = c.get("x")
        for label, ys in c.get("series", {}).items():
            ax.plot(x if x is not None else range(len(ys)), ys, label=label)
        if c.get("log"):
            ax.set_yscale("log")
        ax.set_xlabel(c.get("xlabel", "epoch"))
        ax.set_ylabel(c.get("ylabel", "loss"))
        ax.set_title(f"{name}: learning curve")
        ax.legend(fontsize=8)
        out.append(_img(fig, f"{name} learning curve"))
    return '<div class="grid">' + "\n".join(out) + "</div>"


def _imu(imu: dict) -> str:
    plt = _plt()
    t = np.asarray(imu["t_s"], dtype=float)
    est = np.asarray(imu["est_mm"], dtype=float).reshape(-1, 3)
    tru = np.asarray(imu["true_mm"], dtype=float).reshape(-1, 3)
    fig, axes = plt.subplots(4, 1, figsize=(8, 7), sharex=True)
    for k, a in enumerate(axes[:3]):
        a.plot(t, tru[:, k], "k-", lw=1, label="TRUE")
        a.plot(t, est[:, k], "r-", lw=0.8, alpha=0.8, label="IMU estimate")
        a.set_ylabel(f"{'xyz'[k]} [mm]")
    axes[0].legend(fontsize=8)
    err = np.linalg.norm(est - tru, axis=1)
    axes[3].plot(t, err, "b-", lw=0.8)
    axes[3].set_ylabel("error [mm]")
    axes[3].set_xlabel("t [s]")
    fig.suptitle("IMU TCP estimate vs truth")
    rms = float(np.sqrt((err**2).mean())) if len(err) else float("nan")
    return _img(fig, "imu estimate vs truth") + _table(["n", "RMSE [mm]", "max [mm]"], [(len(err), rms, float(err.max()) if len(err) else None)])


def _kv(d: dict) -> str:
    return _table(["counter", "value"], [(k, v if isinstance(v, (int, float)) else str(v)) for k, v in d.items()])


# ---------------------------------------------------------------------------


def render_report(run: dict) -> str:
    """The report HTML for a run record (see the module docstring)."""
    title = run.get("title") or f"edgecomp report — {run.get('robot', '')}"
    parts = [f"<h1>{_esc(title)}</h1>"]
    meta = [x for x in (run.get("robot"), run.get("created")) if x]
    if meta:
        parts.append(f'<p class="muted">{" · ".join(_esc(m) for m in meta)}</p>')
    sections = [
        ("Accuracy before / after", "accuracy", _accuracy),
        ("Identified geometry", "calibration", _calibration),
        ("Measurement plan (active learning)", "plan", _plan),
        ("Learning curves", "learning_curves", _curves),
        ("IMU TCP estimate", "imu", _imu),
        ("Daemon counters", "daemon", _kv),
    ]
    missing = []
    for head, key, fn in sections:
        if run.get(key):
            parts.append(f"<h2>{_esc(head)}</h2>")
            parts.append(fn(run[key]))
        else:
            missing.append(head)
    for t, tb in (run.get("tables") or {}).items():
        parts.append(f"<h2>{_esc(t)}</h2>")
        parts.append(_table(tb["columns"], tb["rows"]))
    if missing:
        parts.append(f'<p class="muted">Not in this run: {_esc(", ".join(missing))}.</p>')
    body = "\n".join(parts)
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<title>{_esc(title)}</title><style>{_CSS}</style><script>{_SCRIPT}</script></head>"
        f"<body>\n{body}\n</body></html>\n"
    )


def write_report(run: dict, out, *, force: bool = False) -> Path:
    """Render and write the report atomically."""
    from runtime.fileio import atomic_write_text

    return atomic_write_text(out, render_report(run), force=force)


def load_run(path) -> dict:
    """Read a run record (JSON)."""
    from runtime.errors import InputError

    p = Path(path)
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{p}: not a readable run record ({exc})") from None


CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
)


def find_chromium() -> str | None:
    """Path of a Chromium / Chrome binary, or None."""
    import shutil

    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        p = shutil.which(name)
        if p:
            return p
    return None


def check_in_browser(path, *, chromium: str | None = None, screenshot=None, timeout_s: float = 60.0) -> dict:
    """Open the report in headless Chromium; count the figures it drew.

    Returns ``{"figures": n, "drawn": k, "screenshot": path or None}``; the page's
    own script (``_SCRIPT``) counts ``img.ec-figure`` elements with a decoded
    bitmap (``naturalWidth > 0``) after the load event.
    """
    import re
    import subprocess
    import tempfile

    from runtime.errors import InputError

    exe = chromium or find_chromium()
    if exe is None:
        raise InputError("no Chromium found (Debian: apt-get install chromium)")
    url = Path(path).resolve().as_uri()
    with tempfile.TemporaryDirectory() as prof:
        base = [exe, *CHROMIUM_FLAGS, f"--user-data-dir={prof}", "--virtual-time-budget=5000"]
        r = subprocess.run([*base, "--dump-dom", url], capture_output=True, text=True, timeout=timeout_s)
        m_n = re.search(r'data-figures="(\d+)"', r.stdout)
        m_k = re.search(r'data-figures-drawn="(\d+)"', r.stdout)
        if not (m_n and m_k):
            raise InputError(f"{path}: Chromium did not run the page's load script (exit {r.returncode}): {r.stderr[-400:]}")
        shot = None
        if screenshot is not None:
            shot = Path(screenshot).resolve()
            subprocess.run([*base, f"--screenshot={shot}", "--window-size=1200,4000", url],
                           capture_output=True, text=True, timeout=timeout_s)
            if not shot.exists():
                shot = None
    return {"figures": int(m_n.group(1)), "drawn": int(m_k.group(1)), "screenshot": None if shot is None else str(shot)}
