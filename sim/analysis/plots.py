"""Figures for a rendezvous run (paper Sec. VI: "big_fig" 3D snapshots and "top_view").

Everything here works on a *record*: the dict of numpy arrays a run writes to ``record.npz``
(load it with ``dict(np.load(path))``).  The keys used are

* scalars (0-d arrays): ``dt``, ``substeps``, ``horizon``, ``R``, ``r_platform``, ``r_safe``,
  ``h_s``, ``beta``, ``theorem2_bound``, ``eps``;
* ``names`` (M,), ``spots`` (M, 3) landing offsets c_i relative to the platform centre (ENU);
* ``t`` (S+1,), ``x`` (S+1, M, 9), ``xl`` (S+1, 6) boat state [x, y, psi, u, v, r];
* ``fine_t`` (K,), ``fine_p`` (K, M, 3), ``fine_pl`` (K, 3) with K = S * substeps + 1;
* ``plans`` (S, M, N+1, 9) (NaN where the follower did not solve), ``landed`` (S+1, M),
  ``solve_ms`` (S, M), ``lam_P`` (S, M).

Public API:

* :func:`plot_all` writes the six PNGs and returns their paths;
* :func:`pair_distances` and :func:`hc_values` are pure helpers, reusable by metrics code.

The module is stateless: each figure is created, saved and closed inside its own function.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

__all__ = ["SNAPSHOT_STEPS", "hc_values", "pair_distances", "plot_all"]

#: Control steps shown in the 3D snapshot grid (paper Fig. "big_fig").
SNAPSHOT_STEPS: tuple[int, ...] = (0, 5, 10, 13, 17, 23)

DPI = 120
# f1 is orange as in the paper; red is kept for the platform boundary.
_FOLLOWER_COLORS = (
    "tab:orange",
    "tab:blue",
    "tab:green",
    "tab:purple",
    "tab:brown",
    "tab:pink",
    "tab:olive",
    "tab:cyan",
    "tab:gray",
)
_PLATFORM_COLOR = "tab:red"
_BOAT_COLOR = "black"
_STYLE = {
    "font.size": 10,
    "axes.titlesize": 11,
    "axes.labelsize": 10,
    "legend.fontsize": 8,
    "xtick.labelsize": 9,
    "ytick.labelsize": 9,
}


# --------------------------------------------------------------------------------------------
# pure helpers
# --------------------------------------------------------------------------------------------
def pair_distances(fine_p: np.ndarray) -> np.ndarray:
    """Euclidean distances between every follower pair (C = I).

    ``fine_p`` has shape (K, M, 3) (or (M, 3) for a single instant, treated as K = 1).
    Returns shape (K, M*(M-1)/2); column order is ``itertools.combinations(range(M), 2)``,
    i.e. (0,1), (0,2), ..., (0,M-1), (1,2), ...
    """
    p = np.asarray(fine_p, dtype=float)
    if p.ndim == 2:
        p = p[None]
    if p.ndim != 3:
        raise ValueError(f"fine_p must have shape (K, M, 3), got {p.shape}")
    pairs = list(itertools.combinations(range(p.shape[1]), 2))
    if not pairs:
        return np.zeros((p.shape[0], 0))
    i, j = np.array(pairs).T
    return np.linalg.norm(p[:, i, :] - p[:, j, :], axis=-1)


def _sigmoid(a: np.ndarray) -> np.ndarray:
    """1 / (1 + exp(-a)) without overflow warnings."""
    return 0.5 * (1.0 + np.tanh(0.5 * a))


def hc_values(
    fine_p: np.ndarray, fine_pl: np.ndarray, h_s: float, beta: float, r: float
) -> np.ndarray:
    """Funnel constraint h_C(p, c) = p_z - h_s / (1 + exp(-beta (|p_xy - c_xy|^2 - r^2))).

    ``fine_p`` is (K, M, 3) follower positions, ``fine_pl`` is (K, 2) or (K, 3) platform
    centres (only x, y are used: the platform height is zero, as in the paper).
    Returns (K, M); h_C >= 0 means the follower is above the funnel.
    """
    p = np.asarray(fine_p, dtype=float)
    c = np.asarray(fine_pl, dtype=float)
    if p.ndim == 2:
        p = p[None]
    if c.ndim == 1:
        c = c[None]
    d2 = np.sum((p[..., :2] - c[:, None, :2]) ** 2, axis=-1)
    return p[..., 2] - float(h_s) * _sigmoid(float(beta) * (d2 - float(r) ** 2))


# --------------------------------------------------------------------------------------------
# record access
# --------------------------------------------------------------------------------------------
def _scalar(record: dict[str, np.ndarray], key: str, default: float) -> float:
    if key not in record:
        return default
    return float(np.asarray(record[key]).reshape(-1)[0])


def _names(record: dict[str, np.ndarray], m: int) -> list[str]:
    if "names" in record:
        return [str(n) for n in np.asarray(record["names"]).reshape(-1)]
    return [f"f{i + 1}" for i in range(m)]


def _color(i: int) -> str:
    return _FOLLOWER_COLORS[i % len(_FOLLOWER_COLORS)]


def _fine_landed(record: dict[str, np.ndarray], k_fine: int, m: int) -> np.ndarray:
    """(K, M) landed flags at fine resolution (flag of the step the sample belongs to)."""
    if "landed" not in record:
        return np.zeros((k_fine, m), dtype=bool)
    landed = np.asarray(record["landed"], dtype=bool)
    sub = max(int(_scalar(record, "substeps", 1.0)), 1)
    idx = np.minimum(np.arange(k_fine) // sub, landed.shape[0] - 1)
    return landed[idx]


def _save(fig: Figure, path: Path) -> Path:
    try:
        fig.savefig(path, dpi=DPI)
    finally:
        plt.close(fig)
    return path


def _no_data(ax: Axes, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")


_LEGEND_OUTSIDE = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "borderaxespad": 0.0}


def _line_points_axes(ax: Axes, n_per_segment: int = 8) -> np.ndarray:
    """All line vertices of ``ax`` (densified) in axes-fraction coordinates, shape (P, 2)."""
    to_axes = ax.transAxes.inverted()
    chunks = []
    for line in ax.get_lines():
        xy = np.asarray(line.get_xydata(), dtype=float)
        xy = xy[np.all(np.isfinite(xy), axis=1)]
        if len(xy) == 0:
            continue
        pts = to_axes.transform(line.get_transform().transform(xy))
        if len(pts) > 1:
            a = np.linspace(0.0, 1.0, n_per_segment, endpoint=False)[None, :, None]
            seg = pts[:-1, None, :] + a * (pts[1:, None, :] - pts[:-1, None, :])
            pts = np.vstack([seg.reshape(-1, 2), pts[-1:]])
        chunks.append(pts)
    return np.vstack(chunks) if chunks else np.zeros((0, 2))


def _annotate_point(ax: Axes, xy: tuple[float, float], text: str) -> None:
    """Mark ``xy`` and put ``text`` where it covers the fewest plotted line points.

    Call after the axis limits are final (the placement uses axes fractions).
    """
    ax.get_xlim(), ax.get_ylim()  # make sure autoscaling has been applied
    pts = _line_points_axes(ax)
    ax.plot(*xy, marker="o", color="k", mfc="w", ms=7, ls="none", zorder=5)
    fx, fy = ax.transAxes.inverted().transform(ax.transData.transform(xy))
    width = min(0.9, 0.0115 * max(len(s) for s in text.splitlines()))
    height = 0.07 * (text.count("\n") + 1)
    best: tuple[float, float, float] | None = None
    for tx in np.linspace(0.02, 0.98 - width, 7):
        for ty in np.linspace(0.05, 0.93 - height, 7):
            inside = (
                (pts[:, 0] > tx - 0.01)
                & (pts[:, 0] < tx + width + 0.01)
                & (pts[:, 1] > ty - 0.02)
                & (pts[:, 1] < ty + height + 0.02)
            )
            # few covered points first, then a short (but not too short) arrow
            dist = float(np.hypot(tx + 0.5 * width - fx, ty + 0.5 * height - fy))
            score = float(np.count_nonzero(inside)) + 2.0 * abs(dist - 0.35)
            if best is None or score < best[0]:
                best = (score, float(tx), float(ty))
    assert best is not None
    ax.annotate(
        text,
        xy=xy,
        xytext=(best[1], best[2]),
        textcoords="axes fraction",
        ha="left",
        va="bottom",
        arrowprops={"arrowstyle": "->", "color": "0.3"},
        fontsize=9,
        bbox={"boxstyle": "round", "fc": "w", "ec": "0.6", "alpha": 0.9},
        zorder=6,
    )


def _circle(center: Sequence[float], radius: float, n: int = 120) -> tuple[np.ndarray, ...]:
    a = np.linspace(0.0, 2.0 * np.pi, n)
    return center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)


# --------------------------------------------------------------------------------------------
# 1. 3D snapshots
# --------------------------------------------------------------------------------------------
def _snapshot_limits(
    fine_p: np.ndarray, fine_pl: np.ndarray, reach: float, h_s: float
) -> tuple[tuple[float, float], tuple[float, float], tuple[float, float], tuple[float, ...]]:
    """Common x/y/z limits (equal x-y span) and a box aspect for all panels."""
    pts = fine_p[..., :2].reshape(-1, 2)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    pl = fine_pl[:, :2]
    lo = np.min(np.vstack([pts, pl - reach]), axis=0) if pts.size else np.min(pl - reach, axis=0)
    hi = np.max(np.vstack([pts, pl + reach]), axis=0) if pts.size else np.max(pl + reach, axis=0)
    mid = 0.5 * (lo + hi)
    half = 0.5 * float(np.max(hi - lo)) * 1.05
    z = fine_p[..., 2]
    z_top = max(float(np.nanmax(z)) if np.isfinite(z).any() else 0.0, h_s) * 1.08
    z_bot = min(float(np.nanmin(z)) if np.isfinite(z).any() else 0.0, 0.0)
    span = 2.0 * half
    aspect = (1.0, 1.0, float(np.clip((z_top - z_bot) / span, 0.4, 1.0)))
    return (
        (mid[0] - half, mid[0] + half),
        (mid[1] - half, mid[1] + half),
        (z_bot, z_top),
        aspect,
    )


def _draw_platform_3d(ax: Axes, center: np.ndarray, r_platform: float) -> None:
    cx, cy = _circle(center, r_platform)
    verts = [list(zip(cx, cy, np.zeros_like(cx), strict=True))]
    ax.add_collection3d(
        Poly3DCollection(verts, facecolor=_PLATFORM_COLOR, alpha=0.18, edgecolor="none")
    )
    ax.plot(cx, cy, 0.0, color=_PLATFORM_COLOR, lw=1.5)


def _draw_funnel_3d(
    ax: Axes, center: np.ndarray, r_platform: float, h_s: float, beta: float, reach: float
) -> None:
    rho = np.linspace(0.0, reach, 14)
    ang = np.linspace(0.0, 2.0 * np.pi, 25)
    rr, aa = np.meshgrid(rho, ang)
    zz = h_s * _sigmoid(beta * (rr**2 - r_platform**2))
    ax.plot_wireframe(
        center[0] + rr * np.cos(aa),
        center[1] + rr * np.sin(aa),
        zz,
        color="0.35",
        alpha=0.3,
        linewidth=0.5,
    )


def _snapshot_panel(ax: Axes, record: dict[str, np.ndarray], k: int, view: dict) -> None:
    """One 3D snapshot at step ``k``: funnel, platform, spots, paths so far, plans, agents."""
    fine_p, x, spots = view["fine_p"], view["x"], view["spots"]
    plans, landed, r_safe = view["plans"], view["landed"], view["r_safe"]
    center = view["xl"][k, :2]
    _draw_funnel_3d(ax, center, view["r_pl"], view["h_s"], view["beta"], view["reach"])
    _draw_platform_3d(ax, center, view["r_pl"])
    kf = min(k * view["sub"], fine_p.shape[0] - 1)
    for i in range(x.shape[1]):
        col = _color(i)
        spot = center + spots[i, :2]
        sx, sy = _circle(spot, r_safe, 40)
        ax.plot(sx, sy, 0.0, color=col, lw=0.8, alpha=0.8)
        ax.scatter(*spot, 0.0, color=col, marker="x", s=18)
        path_i = fine_p[: kf + 1, i]
        ax.plot(path_i[:, 0], path_i[:, 1], path_i[:, 2], color=col, lw=1.3)
        if plans is not None and k < plans.shape[0]:
            plan = plans[k, i, :, :3]
            plan = plan[np.all(np.isfinite(plan), axis=1)]
            if len(plan) > 1:
                ax.plot(plan[:, 0], plan[:, 1], plan[:, 2], color=col, ls="--", lw=1.0)
        marker = "s" if landed[k, i] else "o"
        ax.scatter(*x[k, i, :3], color=col, marker=marker, s=30, edgecolor="k", linewidth=0.5,
                   depthshade=False)
    xlim, ylim, zlim, aspect = view["limits"]
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_zlim(*zlim)
    ax.set_box_aspect(aspect)
    ax.view_init(elev=24.0, azim=-58.0)
    ax.set_xlabel("x [m]", labelpad=1)
    ax.set_ylabel("y [m]", labelpad=1)
    ax.set_zlabel("z [m]", labelpad=1)
    ax.tick_params(pad=0)
    t = view["t"]
    tk = t[k] if k < len(t) else k * _scalar(record, "dt", 0.2)
    ax.set_title(f"t = {k} steps ({tk:.1f} s)", pad=0)


def _snapshot_legend(fig: Figure, names: list[str], r_safe: float, r_pl: float) -> None:
    handles: list[Line2D | Patch] = [
        Line2D([], [], color=_color(i), marker="o", lw=1.3, label=names[i])
        for i in range(len(names))
    ]
    handles += [
        Line2D([], [], color="0.3", ls="--", lw=1.0, label="predicted plan"),
        Line2D([], [], color="0.3", marker="s", ls="none", label="landed"),
        Line2D([], [], color="0.3", marker="x", ls="none",
               label=f"landing spot (r_safe={r_safe:g} m)"),
        Patch(facecolor=_PLATFORM_COLOR, alpha=0.35, edgecolor=_PLATFORM_COLOR,
              label=f"platform (r={r_pl:g} m)"),
        Line2D([], [], color="0.45", alpha=0.5, lw=0.8, label="funnel h_C = 0"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 8), frameon=False)


def _plot_snapshots(record: dict[str, np.ndarray], path: Path) -> Path:
    x = np.asarray(record["x"], dtype=float)
    fine_p = np.asarray(record["fine_p"], dtype=float)
    fine_pl = np.asarray(record["fine_pl"], dtype=float)
    r_pl, h_s = _scalar(record, "r_platform", 2.5), _scalar(record, "h_s", 2.0)
    reach = r_pl + 1.5  # funnel drawn out to where it has (almost) reached h_s
    view = {
        "x": x, "fine_p": fine_p, "xl": np.asarray(record["xl"], dtype=float),
        "t": np.asarray(record["t"], dtype=float),
        "plans": np.asarray(record["plans"], dtype=float) if "plans" in record else None,
        "spots": np.asarray(record["spots"], dtype=float),
        "landed": np.asarray(record.get("landed", np.zeros(x.shape[:2], bool)), dtype=bool),
        "sub": max(int(_scalar(record, "substeps", 1.0)), 1), "r_pl": r_pl, "h_s": h_s,
        "r_safe": _scalar(record, "r_safe", 0.5), "beta": _scalar(record, "beta", 1.0),
        "reach": reach, "limits": _snapshot_limits(fine_p, fine_pl, reach, h_s),
    }
    fig = plt.figure(figsize=(15.0, 9.6))
    try:
        for n_panel, k_req in enumerate(SNAPSHOT_STEPS):
            ax = fig.add_subplot(2, 3, n_panel + 1, projection="3d")
            _snapshot_panel(ax, record, min(k_req, x.shape[0] - 1), view)
        _snapshot_legend(fig, _names(record, x.shape[1]), view["r_safe"], r_pl)
        fig.suptitle("Rendezvous landing: 3D snapshots (paths so far, plans dashed)")
        fig.subplots_adjust(left=0.0, right=0.98, bottom=0.08, top=0.93, wspace=0.02, hspace=0.08)
        fig.savefig(path, dpi=DPI)
    finally:
        plt.close(fig)
    return path


# --------------------------------------------------------------------------------------------
# 2. top view
# --------------------------------------------------------------------------------------------
def _plot_top_view(record: dict[str, np.ndarray], path: Path) -> Path:
    fine_p = np.asarray(record["fine_p"], dtype=float)
    fine_pl = np.asarray(record["fine_pl"], dtype=float)
    spots = np.asarray(record["spots"], dtype=float)
    m = fine_p.shape[1]
    names = _names(record, m)
    r_pl = _scalar(record, "r_platform", 2.5)
    r_safe = _scalar(record, "r_safe", 0.5)
    c0, c1 = fine_pl[0, :2], fine_pl[-1, :2]

    fig, ax = plt.subplots(figsize=(9.5, 7.0), layout="constrained")
    ax.plot(
        fine_pl[:, 0],
        fine_pl[:, 1],
        color=_BOAT_COLOR,
        ls="-.",
        lw=1.2,
        zorder=4,
        label="boat path (platform centre)",
    )
    ax.plot(*c0, marker=">", color=_BOAT_COLOR, ms=6, ls="none", zorder=4)
    ax.plot(*_circle(c0, r_pl), color=_PLATFORM_COLOR, ls=":", lw=1.2, label="platform at start")
    ax.plot(*_circle(c1, r_pl), color=_PLATFORM_COLOR, lw=1.6, label="platform at end")
    for i in range(m):
        col = _color(i)
        ax.plot(fine_p[:, i, 0], fine_p[:, i, 1], color=col, lw=1.4, label=names[i])
        ax.plot(*fine_p[0, i, :2], marker="o", color=col, mec="k", mew=0.6, ms=7, ls="none")
        ax.plot(*fine_p[-1, i, :2], marker="s", color=col, mec="k", mew=0.6, ms=5, ls="none")
        spot = c1 + spots[i, :2]
        ax.plot(*_circle(spot, r_safe, 60), color=col, lw=0.8, alpha=0.9)
        ax.plot(*spot, marker="x", color=col, ms=6, ls="none")
    ax.plot([], [], marker="o", color="0.5", mec="k", ls="none", label="start")
    ax.plot([], [], marker="s", color="0.5", mec="k", ls="none", label="end")
    ax.plot([], [], marker="x", color="0.5", ls="none", label="spot at end (r_safe circle)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (East) [m]")
    ax.set_ylabel("y (North) [m]")
    ax.set_title("Top view: follower paths and boat path")
    ax.grid(alpha=0.3)
    ax.legend(**_LEGEND_OUTSIDE)
    return _save(fig, path)


# --------------------------------------------------------------------------------------------
# 3. pair distances
# --------------------------------------------------------------------------------------------
def _plot_pair_distances(record: dict[str, np.ndarray], path: Path) -> Path:
    fine_p = np.asarray(record["fine_p"], dtype=float)
    fine_t = np.asarray(record["fine_t"], dtype=float)
    m = fine_p.shape[1]
    names = _names(record, m)
    R = _scalar(record, "R", 1.0)
    d = pair_distances(fine_p)
    pairs = list(itertools.combinations(range(m), 2))

    fig, ax = plt.subplots(figsize=(9.5, 4.8), layout="constrained")
    ax.axhline(R, color=_PLATFORM_COLOR, ls="--", lw=1.3, label=f"R = {R:g} m (min distance)")
    if d.shape[1] == 0 or not np.isfinite(d).any():
        _no_data(ax, "fewer than two followers: no pairs")
    else:
        label_pairs = len(pairs) <= 10
        cmap = plt.get_cmap("tab10")
        for col_idx, (i, j) in enumerate(pairs):
            ax.plot(
                fine_t,
                d[:, col_idx],
                lw=0.8,
                alpha=0.5,
                color=cmap(col_idx % 10) if label_pairs else "0.55",
                label=f"{names[i]}–{names[j]}" if label_pairs else None,
            )
        if not label_pairs:
            ax.plot([], [], lw=0.8, alpha=0.5, color="0.55", label=f"all {len(pairs)} pairs")
        with np.errstate(invalid="ignore"):
            dmin = np.nanmin(np.where(np.isfinite(d), d, np.inf), axis=1)
        dmin[~np.isfinite(dmin)] = np.nan
        ax.plot(fine_t, dmin, color="k", lw=2.4, label="min over pairs")
        k = int(np.nanargmin(dmin))
        col_idx = int(np.nanargmin(d[k]))
        i, j = pairs[col_idx]
        ax.set_ylim(bottom=0.0)
        ax.axhspan(0.0, R, color=_PLATFORM_COLOR, alpha=0.07, lw=0)
        ax.text(
            0.995,
            R,
            f"R = {R:g} m",
            transform=ax.get_yaxis_transform(),
            ha="right",
            va="bottom",
            color=_PLATFORM_COLOR,
            fontsize=9,
        )
        _annotate_point(
            ax,
            (fine_t[k], dmin[k]),
            f"min {dmin[k]:.3f} m at t = {fine_t[k]:.2f} s ({names[i]}–{names[j]})",
        )
    ax.set_xlabel("time [s]")
    ax.set_ylabel("pair distance ‖p_i − p_j‖ [m]")
    ax.set_title("Inter-follower distances (fine samples)")
    ax.grid(alpha=0.3)
    ax.legend(**_LEGEND_OUTSIDE)
    return _save(fig, path)


# --------------------------------------------------------------------------------------------
# 4. h_C margins
# --------------------------------------------------------------------------------------------
def _plot_hc(record: dict[str, np.ndarray], path: Path) -> Path:
    fine_p = np.asarray(record["fine_p"], dtype=float)
    fine_pl = np.asarray(record["fine_pl"], dtype=float)
    fine_t = np.asarray(record["fine_t"], dtype=float)
    m = fine_p.shape[1]
    names = _names(record, m)
    h_s = _scalar(record, "h_s", 2.0)
    beta = _scalar(record, "beta", 1.0)
    r_pl = _scalar(record, "r_platform", 2.5)
    hc = hc_values(fine_p, fine_pl, h_s, beta, r_pl)
    landed = _fine_landed(record, hc.shape[0], m)

    fig, ax = plt.subplots(figsize=(9.5, 4.8), layout="constrained")
    ax.axhline(0.0, color=_PLATFORM_COLOR, ls="--", lw=1.3, label="h_C = 0 (funnel surface)")
    for i in range(m):
        col = _color(i)
        air = np.where(landed[:, i], np.nan, hc[:, i])
        ax.plot(fine_t, air, color=col, lw=1.4, label=names[i])
        if landed[:, i].any():
            # keep the first landed sample so the line joins; landed part is faded
            first = int(np.argmax(landed[:, i]))
            on = np.where(np.arange(len(fine_t)) >= max(first - 1, 0), hc[:, i], np.nan)
            ax.plot(fine_t, on, color=col, lw=1.0, ls=":", alpha=0.7)
    if landed.any():
        ax.plot([], [], color="0.4", ls=":", label="after landing (constraint off)")
    air_all = np.where(landed, np.nan, hc)
    scope = "airborne"
    if not np.isfinite(air_all).any():
        air_all, scope = hc, "all samples"
    if np.isfinite(air_all).any():
        k, i = np.unravel_index(int(np.nanargmin(air_all)), air_all.shape)
        v = air_all[k, i]
        _annotate_point(
            ax,
            (fine_t[k], v),
            f"min h_C ({scope}) = {v:.3f} m\nat t = {fine_t[k]:.2f} s ({names[i]})",
        )
    else:
        _no_data(ax, "no finite h_C values")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("h_C(p_i, c) [m]")
    ax.set_title(f"Funnel constraint margin h_C (h_s = {h_s:g} m, β = {beta:g}, r = {r_pl:g} m)")
    ax.grid(alpha=0.3)
    ax.legend(**_LEGEND_OUTSIDE)
    return _save(fig, path)


# --------------------------------------------------------------------------------------------
# 5. lambda_max(P)
# --------------------------------------------------------------------------------------------
def _plot_lambda(record: dict[str, np.ndarray], path: Path) -> Path:
    lam = np.asarray(record["lam_P"], dtype=float)
    t = np.asarray(record["t"], dtype=float)[: lam.shape[0]]
    m = lam.shape[1]
    names = _names(record, m)
    bound = _scalar(record, "theorem2_bound", float("nan"))

    fig, ax = plt.subplots(figsize=(9.5, 4.8), layout="constrained")
    for i in range(m):
        ax.plot(t, lam[:, i], color=_color(i), lw=1.4, marker=".", ms=4, label=names[i])
    if np.isfinite(bound):
        ax.axhline(
            bound, color=_PLATFORM_COLOR, ls="--", lw=1.3, label=f"Theorem 2 bound = {bound:.3f} m²"
        )
    if np.isfinite(lam).any():
        k, i = np.unravel_index(int(np.nanargmax(lam)), lam.shape)
        v = lam[k, i]
        top = max(float(np.nanmax(lam)), bound if np.isfinite(bound) else 0.0)
        ax.set_ylim(0.0, 1.15 * top if top > 0 else 1.0)
        _annotate_point(ax, (t[k], v), f"max λ = {v:.4f} m² at t = {t[k]:.2f} s ({names[i]})")
    else:
        _no_data(ax, "no finite λ_max(P) values")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("λ_max(P_p,l) [m²]")
    ax.set_title("Leader-prediction position covariance (max over horizon)")
    ax.grid(alpha=0.3)
    ax.legend(**_LEGEND_OUTSIDE)
    return _save(fig, path)


# --------------------------------------------------------------------------------------------
# 6. solve times
# --------------------------------------------------------------------------------------------
def _plot_solve_times(record: dict[str, np.ndarray], path: Path) -> Path:
    ms = np.asarray(record["solve_ms"], dtype=float).reshape(-1)
    ms = ms[np.isfinite(ms)]

    use_log = False
    fig, ax = plt.subplots(figsize=(9.5, 4.8), layout="constrained")
    if ms.size == 0:
        _no_data(ax, "no finite solve times")
        ax.plot([], [], label="no data")
    else:
        lo, hi = float(ms.min()), float(ms.max())
        use_log = lo > 0 and hi / lo > 10.0
        n_bins = int(np.clip(np.sqrt(ms.size) * 2, 10, 60))
        if use_log:
            bins = np.geomspace(lo, hi * 1.0001, n_bins + 1)
            ax.set_xscale("log")
        elif hi > lo:
            bins = np.linspace(lo, hi, n_bins + 1)
        else:
            bins = np.linspace(lo - 0.5, hi + 0.5, 3)
        ax.hist(
            ms,
            bins=bins,
            color="tab:blue",
            alpha=0.7,
            edgecolor="white",
            label=f"solves (n = {ms.size})",
        )
        med, p99 = float(np.median(ms)), float(np.percentile(ms, 99))
        ax.axvline(med, color="k", lw=1.6, label=f"median = {med:.1f} ms")
        ax.axvline(p99, color=_PLATFORM_COLOR, ls="--", lw=1.6, label=f"p99 = {p99:.1f} ms")
    ax.set_xlabel("solve time per follower per step [ms]" + (" (log scale)" if use_log else ""))
    ax.set_ylabel("count")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title("MPC solve times")
    ax.grid(alpha=0.3)
    ax.legend(**_LEGEND_OUTSIDE)
    return _save(fig, path)


# --------------------------------------------------------------------------------------------
# entry point
# --------------------------------------------------------------------------------------------
def plot_all(record: dict[str, np.ndarray], out_dir: Path) -> list[Path]:
    """Write the six figures of a run into ``out_dir`` (created if needed).

    Returns the paths, in order: snapshots_3d, top_view, pair_distances, hc_margins,
    lambda_P, solve_times (all ``.png``).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs = (
        ("snapshots_3d.png", _plot_snapshots),
        ("top_view.png", _plot_top_view),
        ("pair_distances.png", _plot_pair_distances),
        ("hc_margins.png", _plot_hc),
        ("lambda_P.png", _plot_lambda),
        ("solve_times.png", _plot_solve_times),
    )
    with plt.rc_context(_STYLE):
        return [fn(record, out / name) for name, fn in jobs]
