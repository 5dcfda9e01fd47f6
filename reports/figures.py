"""Figures shared by the reports and the paper experiments (matplotlib, no display).

Each function returns a :class:`matplotlib.figure.Figure`; :func:`save_figure` writes it
as PNG and PDF atomically, :func:`png_bytes` as bytes for the reports.
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import polars as pl
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from ..core.outputs import write_with
from ..kernels.safeset import SafeSet
from ..systems import System

if TYPE_CHECKING:
    from .panels import FlightPanels

plt.rcParams.update({"svg.fonttype": "none", "figure.dpi": 100, "font.size": 9})
COLOURS = {"recorded": "0.45", "standard": "tab:red", "validated": "tab:blue", "none": "0.3"}


def constraint_interval(system: System) -> tuple[float, float] | None:
    """The interval of the tracked state inside K (others at mid-grid), if bounded."""
    if system.tracked is None:
        return None
    i = system.state_index(system.tracked)
    line = np.linspace(system.grid_min[i], system.grid_max[i], 2001)
    X = np.tile(0.5 * (system.grid_min + system.grid_max), (line.size, 1))
    X[:, i] = line
    inside = line[system.l_batch(X) >= 0]
    return (float(inside.min()), float(inside.max())) if inside.size else None


def _shade(ax: plt.Axes, t: np.ndarray, mask: np.ndarray, colour: str, label: str) -> None:
    """Shade the time intervals where ``mask`` holds."""
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    for k, (a, b) in enumerate(zip(starts, ends, strict=True)):
        ax.axvspan(
            t[a],
            t[min(b + 1, len(t) - 1)],
            color=colour,
            alpha=0.18,
            lw=0,
            label=label if k == 0 else None,
        )


def trajectory_figure(
    system: System, traces: Mapping[str, pl.DataFrame], title: str, shade: str | None = None
) -> Figure:
    """The tracked state of each trace on one time axis, with K, the reference, the
    safe-control intervals (of ``shade``, default the last trace with a supervisor) and
    the contractions of the validated supervisor marked."""
    name = system.tracked or system.state_names[0]
    fig, ax = plt.subplots(figsize=(8.0, 3.6), layout="constrained")
    band = constraint_interval(system)
    if band is not None:
        ax.axhline(band[0], color="k", lw=0.8, ls="--")
        ax.axhline(band[1], color="k", lw=0.8, ls="--", label="K")
    ref_drawn = False
    for label, tr in traces.items():
        t = tr["t"].to_numpy()
        if "ref" in tr.columns and not ref_drawn:
            ax.plot(t, tr["ref"].to_numpy(), color="0.7", lw=0.8, label="reference")
            ref_drawn = True
        colour = next((c for k, c in COLOURS.items() if label.startswith(k)), None)
        dashed = label.startswith("validated") and len(traces) > 2  # over the standard's
        ax.plot(
            t, tr[name].to_numpy(), lw=1.0, color=colour, ls="--" if dashed else "-", label=label
        )
        if "raised" in tr.columns:
            raised = tr["raised"].to_numpy()
            if raised.any():
                ax.plot(
                    t[raised],
                    tr[name].to_numpy()[raised],
                    "v",
                    ms=3,
                    color=colour,
                    label=f"{label}: contraction",
                )
    with_safe = [k for k, tr in traces.items() if "safe" in tr.columns]
    target = shade if shade in traces else (with_safe[-1] if with_safe else None)
    if target is not None:
        tr = traces[target]
        _shade(
            ax,
            tr["t"].to_numpy(),
            tr["safe"].to_numpy(),
            COLOURS.get(target, "tab:green"),
            f"{target}: safe control u*",
        )
    ax.set_xlabel("t [s]")
    ax.set_ylabel(f"{name}")
    ax.set_title(title)
    fig.legend(loc="outside lower center", fontsize=7, ncols=4, frameon=False)
    return fig


def flight_figure(panels: FlightPanels, title: str) -> Figure:
    """The PDF's view of one flight (the HTML's panels, static): on one time axis the
    tracked state with K and the exits, V with V_L, each measured disturbance against
    D(x), the desired against the applied control with the ``u*`` stretches; beside
    them the phase portrait over the safe set's section."""
    from .panels import STYLE

    dash = {"dotted": ":", "dashed": "--", "solid": "-"}
    runs = panels.runs
    val = runs.get("validated")
    channels = [c for c in panels.channels if val is not None and f"d_meas_{c}" in val.data.columns
                and not val.data[f"d_meas_{c}"].is_nan().all()]  # fmt: skip
    n = 3 + len(channels)
    height = 1.45 * n + 0.7
    fig = plt.figure(figsize=(10.0, height))  # fixed margins: a layout engine costs 0.7 s
    grid = fig.add_gridspec(n, 2, width_ratios=(3.0, 1.25), left=0.065, right=0.985,
                            bottom=0.5 / height, top=1 - 0.45 / height, hspace=0.28,
                            wspace=0.16)  # fmt: skip
    axes = [fig.add_subplot(grid[0, 0])]
    axes += [fig.add_subplot(grid[i, 0], sharex=axes[0]) for i in range(1, n)]
    phase = fig.add_subplot(grid[: min(2, n), 1])

    def line(ax: plt.Axes, kind: str, x: str, y: str, **kw: object) -> None:
        colour, style, width = STYLE[kind]
        d = runs[kind].data
        args = {"color": colour, "ls": dash[style], "lw": 0.8 * width, "label": kind}
        ax.plot(d[x].to_numpy(), d[y].to_numpy(), **(args | kw))

    name, top = panels.tracked, axes[0]
    if panels.K is not None:
        for v in panels.K:
            top.axhline(v, color="k", lw=0.8, ls="-.")
    ref = next((r for r in runs.values() if "ref" in r.data.columns), None)
    if ref is not None:
        top.plot(ref.data["t"].to_numpy(), ref.data["ref"].to_numpy(), color="#009E73", lw=0.8,
                 label="reference")  # fmt: skip
    for kind, run in runs.items():
        line(top, kind, "t", name)
        for e in run.events:
            top.plot(e["t"], e["value"], "x" if e["kind"] == "exit" else "s", ms=6, mew=1.5,
                     color=STYLE[kind][0])  # fmt: skip
            if run.supervised:
                for ax in axes:
                    ax.axvline(e["t"], color=STYLE[kind][0], lw=0.9, ls="--")
    top.set_ylabel(name)
    top.legend(loc="upper right", fontsize=7, ncols=4)
    axes[1].axhline(0.0, color="k", lw=0.8)
    for kind, run in runs.items():
        if run.supervised:
            line(axes[1], kind, "t", "V")
            line(axes[1], kind, "t", "V_L", lw=0.7, alpha=0.7, ls="-.", label=f"{kind}: V_L")
    axes[1].set_ylabel("V")
    axes[1].legend(loc="upper right", fontsize=7, ncols=4)
    for ax, c in zip(axes[2:], channels, strict=False):
        d = val.data  # type: ignore[union-attr]
        t = d["t"].to_numpy()
        ax.fill_between(t, d[f"D_lo_{c}"].to_numpy(), d[f"D_hi_{c}"].to_numpy(),
                        color=STYLE["validated"][0], alpha=0.18, lw=0, label="D(x)")  # fmt: skip
        ax.plot(t, d[f"d_meas_{c}"].to_numpy(), color="0.2", lw=0.7, label="measured d")
        if val.raised.size:  # type: ignore[union-attr]
            at = np.searchsorted(t, val.raised).clip(0, len(t) - 1)  # type: ignore[union-attr]
            ax.plot(t[at], d[f"d_meas_{c}"].to_numpy()[at], "v", ms=4, color="#e7298a",
                    label="contraction")  # fmt: skip
        ax.set_ylabel(f"d_{c}")
        ax.legend(loc="upper right", fontsize=7, ncols=3)
    u, ctrl = panels.controls[0], axes[-1]
    for kind, run in runs.items():
        if run.supervised:
            if run.safe:  # one collection, not a patch per stretch
                lo, hi = panels.u_bounds
                ctrl.broken_barh([(a, b - a) for a, b in run.safe], (lo, hi - lo),
                                 color=STYLE[kind][0], alpha=0.12, lw=0,
                                 label=f"{kind}: u* acted")  # fmt: skip
            if f"{u}_desired" in run.data.columns:
                line(ctrl, kind, "t", f"{u}_desired", lw=0.6, alpha=0.6, ls="-",
                     label=f"{kind}: desired")  # fmt: skip
            line(ctrl, kind, "t", u, label=f"{kind}: applied")
    ctrl.set_ylabel(u)
    ctrl.set_xlabel("t [s]")
    ctrl.legend(loc="upper right", fontsize=7, ncols=3)
    sec = panels.section
    if sec is not None:
        for ln in sec.lines:
            phase.plot(ln[:, 0], ln[:, 1], color="k", lw=1.0)
        a, b = sec.names
        for kind, run in runs.items():
            if a in run.data.columns and b in run.data.columns:
                line(phase, kind, a, b)
        phase.set_xlabel(a)
        phase.set_ylabel(b)
        at = ", ".join(f"{k} = {v:g}" for k, v in sec.fixed.items())
        phase.set_title(f"over Omega_{panels.omega} at {at}", fontsize=8)
    fig.suptitle(title, fontsize=10)
    return fig


def slices_figure(
    sets: Mapping[str, tuple[SafeSet, float]],
    dims: tuple[int, int],
    fixed: Mapping[int, float],
    title: str,
) -> Figure:
    """Level curves ``V = level`` of each safe set on a 2-D section (other states fixed)."""
    fig, ax = plt.subplots(figsize=(5.2, 4.0), layout="constrained")
    styles = ["-", "--", ":", "-."]
    handles = []
    for k, (label, (safe, level)) in enumerate(sets.items()):
        xa, xb, V = safe.slice2d(dims, dict(fixed), resolution=241)
        ax.contour(xa, xb, V.T, levels=[level], colors=[f"C{k}"], linestyles=styles[k % 4])
        handles.append(Line2D([], [], color=f"C{k}", ls=styles[k % 4], label=label))
    names = next(iter(sets.values()))[0].grid.names
    ax.set_xlabel(names[dims[0]])
    ax.set_ylabel(names[dims[1]])
    ax.set_title(title)
    ax.legend(handles=handles, loc="upper right", fontsize=7)
    return fig


def save_figure(fig: Figure, stem: Path) -> list[Path]:
    """Write ``stem.png`` and ``stem.pdf`` atomically; closes the figure."""
    stem.parent.mkdir(parents=True, exist_ok=True)
    paths = []
    for ext in ("png", "pdf"):
        path = stem.with_suffix(f".{ext}")
        write_with(path, lambda tmp, ext=ext: fig.savefig(tmp, format=ext, dpi=150))
        paths.append(path)
    plt.close(fig)
    return paths


def png_bytes(fig: Figure, dpi: int = 110) -> bytes:
    """The figure as PNG bytes; closes the figure."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()


def section_point(system: System, safe: SafeSet, dims: tuple[int, int]) -> dict[int, float]:
    """Where a 2-D section cuts the other states: 0 where the grid holds it, else its
    middle (the quadrotor's rotor speed: 430 rad/s, near hover)."""
    fixed = {}
    for i in range(safe.grid.ndim):
        if i not in dims:
            lo, hi = safe.grid.lo[i], safe.grid.hi[i]
            fixed[i] = 0.0 if lo <= 0.0 <= hi else 0.5 * (lo + hi)
    return fixed


def disturbance_figure(
    system: System, tables: Mapping[str, object], channel: str, title: str
) -> Figure:
    """GP mean and ``m sigma`` band of ``channel`` along the table's first state, the
    others at 0 (or mid-range), one curve per table (:class:`DisturbanceTable`)."""
    fig, ax = plt.subplots(figsize=(6.4, 3.2), layout="constrained")
    prior_lo = system.d_prior_lo[system.channel_index(channel)]
    prior_hi = system.d_prior_hi[system.channel_index(channel)]
    dim_name = ""
    for k, (label, table) in enumerate(tables.items()):
        i = table.dims[0]  # type: ignore[attr-defined]
        dim_name = system.state_names[i]
        lo = table.lo[0]  # type: ignore[attr-defined]
        hi = lo + table.dx[0] * (table.shape[0] - 1)  # type: ignore[attr-defined]
        s = np.linspace(lo, hi, 200)
        X = np.zeros((s.size, system.nx))
        for j, d in enumerate(table.dims):  # type: ignore[attr-defined]
            a = table.lo[j]  # type: ignore[attr-defined]
            b = a + table.dx[j] * (table.shape[j] - 1)  # type: ignore[attr-defined]
            X[:, d] = 0.0 if a <= 0.0 <= b else 0.5 * (a + b)
        X[:, i] = s
        mu, sd = table.at_many(X)  # type: ignore[attr-defined]
        c = table.channels.index(channel)  # type: ignore[attr-defined]
        m = float(table.m[c])  # type: ignore[attr-defined]
        ax.plot(s, mu[:, c], color=f"C{k}", lw=1.2, label=f"{label}: mean")
        ax.fill_between(
            s,
            mu[:, c] - m * sd[:, c],
            mu[:, c] + m * sd[:, c],
            color=f"C{k}",
            alpha=0.15,
            lw=0,
            label=f"{label}: +/- {m:g} sigma",
        )
    ax.axhline(prior_lo, color="k", ls=":", lw=0.8, label="prior D0")
    ax.axhline(prior_hi, color="k", ls=":", lw=0.8)
    ax.set_xlabel(dim_name)
    ax.set_ylabel(f"d_{channel}")
    ax.set_title(title)
    fig.legend(loc="outside lower center", fontsize=7, ncols=3, frameon=False)
    return fig
