"""`rdv replay DIR`: redraw a run's figures from its record, and render the landing as a movie
(top and side view: the boat and platform moving, each follower's path so far and the plan it
made at that step, dashed beside it), so a run can be looked at without running it again.
"""

from __future__ import annotations

import shutil
import sys
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.animation import FFMpegWriter, PillowWriter
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Polygon

from sim.analysis.plots import plot_all
from sim.analysis.records import RunDirError, load_run

__all__ = ["ANIMATION_STEM", "ReplayWarning", "animate", "animation_frames", "main", "replay"]

ANIMATION_STEM = "landing"
_COLORS = ("tab:orange", "tab:blue", "tab:green", "tab:purple", "tab:brown", "tab:pink",
           "tab:olive", "tab:cyan", "tab:gray")  # as in sim/plots.py: f1 orange, as the paper
_PLATFORM = "tab:red"


class ReplayWarning(UserWarning):
    """The requested output could not be made as asked (e.g. MP4 without ffmpeg)."""


def _scalar(rec: dict[str, np.ndarray], key: str, default: float) -> float:
    return float(np.asarray(rec[key]).reshape(-1)[0]) if key in rec else default


def animation_frames(rec: dict[str, np.ndarray], frames_per_step: int = 2) -> np.ndarray:
    """Fine-sample indices shown as frames: `frames_per_step` per control step, plus the end.

    A run of S steps gives S * frames_per_step + 1 frames (fewer if frames_per_step exceeds
    the plant substeps: the frames are distinct samples).
    """
    sub = max(int(_scalar(rec, "substeps", 1)), 1)
    k_last = np.asarray(rec["fine_t"]).shape[0] - 1
    per = int(np.clip(frames_per_step, 1, sub))
    phases = (np.arange(per) * sub) // per
    steps = k_last // sub
    idx = (np.arange(steps)[:, None] * sub + phases[None, :]).reshape(-1)
    return np.append(idx, k_last).astype(int)


def _hull(cx: float, cy: float, psi: float, r: float) -> np.ndarray:
    """Outline of the boat under its platform (length 2.8 r, beam 1.5 r), bow along psi."""
    L, B = 1.4 * r, 0.75 * r
    local = np.array([[L, 0.0], [0.6 * L, B], [-L, B], [-L, -B], [0.6 * L, -B]])
    c, s = np.cos(psi), np.sin(psi)
    return local @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])


def _limits(values: list[np.ndarray], pad: float) -> tuple[float, float]:
    v = np.concatenate([np.asarray(a, float).reshape(-1) for a in values])
    v = v[np.isfinite(v)]
    return float(v.min() - pad), float(v.max() + pad)


class _Landing:
    """The two views of a run's landing, drawn once; :meth:`draw` moves them to a frame."""

    def __init__(self, rec: dict[str, np.ndarray]) -> None:
        self.fine_p = np.asarray(rec["fine_p"], float)  # (K, M, 3)
        self.fine_pl = np.asarray(rec["fine_pl"], float)  # (K, 3)
        self.fine_t = np.asarray(rec["fine_t"], float)
        self.xl = np.asarray(rec["xl"], float)
        self.plans = np.asarray(rec["plans"], float)  # (S, M, N+1, 9)
        self.landed = np.asarray(rec["landed"], bool)
        self.spots = np.asarray(rec["spots"], float)
        self.names = [str(n) for n in np.asarray(rec["names"]).reshape(-1)]
        self.M, self.S = self.fine_p.shape[1], self.plans.shape[0]
        self.sub = max(int(_scalar(rec, "substeps", 1)), 1)
        self.dt = _scalar(rec, "dt", 0.2)
        self.r_pl, self.h_s = _scalar(rec, "r_platform", 2.5), _scalar(rec, "h_s", 2.0)
        self.beta, self.r_safe = _scalar(rec, "beta", 1.0), _scalar(rec, "r_safe", 0.5)
        self._axes()
        self._vehicles()
        self._legend()

    def _axes(self) -> None:
        fine_p, plans, fine_pl, r_pl = self.fine_p, self.plans, self.fine_pl, self.r_pl
        reach = r_pl * 1.6
        xs = [fine_p[..., 0], plans[..., 0], fine_pl[:, 0] - reach, fine_pl[:, 0] + reach]
        ys = [fine_p[..., 1], plans[..., 1], fine_pl[:, 1] - reach, fine_pl[:, 1] + reach]
        xlim, ylim = _limits(xs, 0.5), _limits(ys, 0.5)
        zlim = (-0.3, max(_limits([fine_p[..., 2], plans[..., 2]], 0.0)[1], self.h_s) * 1.08)
        fig, (top, side) = plt.subplots(1, 2, figsize=(11.0, 5.0), width_ratios=(1.0, 1.25))
        fig.subplots_adjust(left=0.06, right=0.98, bottom=0.2, top=0.88, wspace=0.2)
        top.set(xlim=xlim, ylim=ylim, aspect="equal", xlabel="x (east) [m]",
                ylabel="y (north) [m]", title="top view")
        side.set(xlim=xlim, ylim=zlim, xlabel="x (east) [m]", ylabel="z [m]",
                 title="side view (funnel through the platform centre)")
        for ax in (top, side):
            ax.grid(alpha=0.3)
        self.fig, self.top, self.side = fig, top, side
        self.hull = Polygon(_hull(0, 0, 0, r_pl), closed=True, fc="0.85", ec="k", lw=1.0,
                            zorder=1)
        top.add_patch(self.hull)
        self.deck = Circle((0, 0), r_pl, fc=_PLATFORM, alpha=0.2, ec=_PLATFORM, lw=1.5,
                           zorder=2)
        top.add_patch(self.deck)
        self.deck_side, = side.plot([], [], color=_PLATFORM, lw=4, solid_capstyle="butt",
                                    zorder=2)
        self.hull_side, = side.plot([], [], color="k", lw=2, zorder=1)
        self.funnel, = side.plot([], [], color="0.4", lw=1.0, ls="-.", zorder=1)
        self.rho = np.linspace(-(xlim[1] - xlim[0]), xlim[1] - xlim[0], 400)

    def _vehicles(self) -> None:
        self.art = []
        for i in range(self.M):
            col = _COLORS[i % len(_COLORS)]
            a = {
                "spot": self.top.plot([], [], color=col, marker="x", ms=6, ls="none",
                                      zorder=3)[0],
                "spot_ring": Circle((0, 0), self.r_safe, fill=False, ec=col, lw=0.6,
                                    alpha=0.7),
            }
            self.top.add_patch(a["spot_ring"])
            for view, ax in (("t", self.top), ("s", self.side)):
                a[f"path_{view}"] = ax.plot([], [], color=col, lw=1.4, zorder=4)[0]
                a[f"plan_{view}"] = ax.plot([], [], color=col, lw=1.0, ls="--", alpha=0.9,
                                            zorder=4)[0]
                a[f"pos_{view}"] = ax.plot([], [], color=col, marker="o", mec="k", mew=0.5,
                                           ms=7, ls="none", zorder=5)[0]
            self.art.append(a)

    def _legend(self) -> None:
        self.label = self.fig.text(0.5, 0.95, "", ha="center", va="center", fontsize=12)
        handles = [Line2D([], [], color=_COLORS[i % len(_COLORS)], marker="o",
                          label=self.names[i]) for i in range(self.M)]
        handles += [Line2D([], [], color="0.3", ls="--", label="plan made at this step"),
                    Line2D([], [], color="0.3", marker="s", ls="none", label="landed"),
                    Line2D([], [], color=_PLATFORM, lw=4,
                           label=f"platform (r = {self.r_pl:g} m)"),
                    Line2D([], [], color="0.4", ls="-.", label="funnel h_C = 0")]
        self.fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 6),
                        frameon=False, fontsize=8)

    def draw(self, k: int) -> None:
        sub, S, r_pl = self.sub, self.S, self.r_pl
        s = min(k // sub, S - 1)  # the plan on show was made at this control step
        s_state = min(k // sub, self.landed.shape[0] - 1)
        c = self.fine_pl[k]
        self.hull.set_xy(_hull(c[0], c[1], self.xl[s_state, 2], r_pl))
        self.deck.set_center((c[0], c[1]))
        self.deck_side.set_data([c[0] - r_pl, c[0] + r_pl], [0.0, 0.0])
        self.hull_side.set_data([c[0] - 1.4 * r_pl, c[0] + 1.4 * r_pl], [-0.1, -0.1])
        rho = self.rho
        self.funnel.set_data(c[0] + rho, self.h_s / (1.0 + np.exp(-self.beta * (rho**2
                                                                             - r_pl**2))))
        for i, a in enumerate(self.art):
            spot = (c[0] + self.spots[i, 0], c[1] + self.spots[i, 1])
            a["spot"].set_data([spot[0]], [spot[1]])
            a["spot_ring"].set_center(spot)
            p = self.fine_p[: k + 1, i]
            plan = self.plans[s, i, :, :3] if k < S * sub else np.full((1, 3), np.nan)
            down = bool(self.landed[s_state, i])
            for view, (u, v) in (("t", (0, 1)), ("s", (0, 2))):
                a[f"path_{view}"].set_data(p[:, u], p[:, v])
                a[f"plan_{view}"].set_data(plan[:, u], plan[:, v])
                a[f"pos_{view}"].set_data([p[-1, u]], [p[-1, v]])
                a[f"pos_{view}"].set_marker("s" if down else "o")
        n_down = int(self.landed[s_state].sum())
        self.label.set_text(f"step {k // sub}" + (f" + {k % sub}/{sub}" if k % sub else "")
                            + f"   t = {self.fine_t[k]:.2f} s   (dt = {self.dt:g} s)   "
                            f"landed {n_down}/{self.M}")


def animate(rec: dict[str, np.ndarray], path: Path, fps: float = 8.0, frames_per_step: int = 2,
            dpi: int = 80) -> Path:
    """Render the landing of `rec` to `path` (.gif with Pillow, .mp4 with ffmpeg).

    Artists are created once and only their data change per frame, which keeps a 40-step run
    to a few seconds.
    """
    scene = _Landing(rec)
    path = Path(path)
    writer = FFMpegWriter(fps=fps) if path.suffix == ".mp4" else PillowWriter(fps=fps)
    try:
        # grab_frame renders the figure once per frame (FuncAnimation.save would render twice)
        with writer.saving(scene.fig, str(path), dpi):
            for k in animation_frames(rec, frames_per_step):
                scene.draw(int(k))
                writer.grab_frame()
    finally:
        plt.close(scene.fig)
    return path


def replay(run_dir: str | Path, out_dir: str | Path | None = None, animation: bool = True,
           fmt: str = "gif", frames_per_step: int = 2) -> list[Path]:
    """Redraw every figure of the run in `run_dir` into `out_dir` (default: the run directory)
    and, if `animation`, render landing.gif (or landing.mp4). Returns the written paths.

    MP4 needs ffmpeg; without it the movie is a GIF and a ReplayWarning says so.
    """
    if fmt not in ("gif", "mp4"):
        raise ValueError(f"fmt must be 'gif' or 'mp4', got {fmt!r}")
    run = load_run(run_dir)
    out = Path(out_dir) if out_dir is not None else run.path
    out.mkdir(parents=True, exist_ok=True)
    written = plot_all(run.record, out)
    if animation:
        if fmt == "mp4" and shutil.which("ffmpeg") is None:
            warnings.warn("ffmpeg not found: writing the animation as GIF instead of MP4",
                          ReplayWarning, stacklevel=2)
            fmt = "gif"
        written.append(animate(run.record, out / f"{ANIMATION_STEM}.{fmt}",
                               frames_per_step=frames_per_step))
    return written


def main(args) -> int:
    """`rdv replay DIR [--out] [--no-animation] [--format gif|mp4]`."""
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ReplayWarning)
            paths = replay(args.dir, getattr(args, "out", None),
                           animation=not getattr(args, "no_animation", False),
                           fmt=getattr(args, "format", None) or "gif")
        for w in caught:
            print(f"rdv: {w.message}", file=sys.stderr)
    except RunDirError as exc:
        print(f"rdv: {exc}", file=sys.stderr)
        return 2
    for p in paths:
        print(f"wrote {p}")
    return 0
