"""sim.analysis.replay on a real (short) run: every figure plot_all draws is redrawn, and the
GIF holds one frame per shown sample (read back with PIL)."""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import sim.analysis.replay as replay_mod
from sim.analysis.replay import ReplayWarning, animation_frames, main, replay

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"
PLOTS = ("snapshots_3d.png", "top_view.png", "pair_distances.png", "hc_margins.png",
         "lambda_P.png", "solve_times.png")




def _first_steps(run_dir: Path, dest: Path, steps: int) -> Path:
    """A copy of the run cut to its first `steps` control steps (a quick movie)."""
    dest.mkdir()
    for name in ("metrics.json", "config.json"):
        shutil.copy(run_dir / name, dest / name)
    with np.load(run_dir / "record.npz") as z:
        rec = {k: z[k] for k in z.files}
    sub = int(rec["substeps"])
    S = rec["solve_ms"].shape[0]
    for k, v in rec.items():
        if v.ndim and v.shape[0] == S + 1:
            rec[k] = v[: steps + 1]
        elif v.ndim and v.shape[0] == S:
            rec[k] = v[:steps]
        elif k.startswith("fine_"):
            rec[k] = v[: steps * sub + 1]
    np.savez_compressed(dest / "record.npz", **rec)
    return dest


def test_animation_frames() -> None:
    rec = {"substeps": np.array(10), "fine_t": np.arange(5 * 10 + 1) * 0.02}
    np.testing.assert_array_equal(animation_frames(rec, 1), [0, 10, 20, 30, 40, 50])
    f2 = animation_frames(rec, 2)
    assert len(f2) == 11 and f2[1] == 5 and f2[-1] == 50
    assert len(animation_frames(rec, 50)) == 51  # never more than one per plant substep


def test_replay_redraws_every_plot_and_the_movie(run_dir: Path, tmp_path: Path) -> None:
    run_dir = _first_steps(run_dir, tmp_path / "cut", 12)  # a dozen steps: a movie that moves
    out = tmp_path / "replay"
    t0 = time.perf_counter()
    replay(run_dir, tmp_path / "plots_only", animation=False)
    plots_s = time.perf_counter() - t0  # this machine's pace, now: the yardstick
    t0 = time.perf_counter()
    paths = replay(run_dir, out, frames_per_step=1)
    elapsed = time.perf_counter() - t0
    assert [p.name for p in paths] == [*PLOTS, "landing.gif"]
    for p in paths[:-1]:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
    with np.load(run_dir / "record.npz") as z:
        steps = z["solve_ms"].shape[0]
    with Image.open(paths[-1]) as gif:
        assert gif.format == "GIF"
        assert gif.n_frames == steps + 1  # one per control step and the final state
        w, h = gif.size
        assert w > 600 and h > 300
        gif.seek(gif.n_frames // 2)
        middle = np.asarray(gif.convert("RGB"))
        gif.seek(gif.n_frames - 1)
        assert not np.array_equal(middle, np.asarray(gif.convert("RGB")))  # it moves
    # the movie's artists are made once and only moved: its frames cost a few plots' worth
    assert elapsed < 10.0 * plots_s, (elapsed, plots_s)


def test_no_animation_writes_only_the_plots(run_dir: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    d = _first_steps(run_dir, tmp_path / "short", 3)
    out = tmp_path / "figs"
    args = argparse.Namespace(dir=str(d), out=str(out), no_animation=True, format="gif")
    assert main(args) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(PLOTS)
    assert capsys.readouterr().out.count("wrote ") == len(PLOTS)


def test_mp4_without_ffmpeg_falls_back_to_gif(run_dir: Path, tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    d = _first_steps(run_dir, tmp_path / "short", 3)
    monkeypatch.setattr(replay_mod.shutil, "which", lambda name: None)
    monkeypatch.setattr(replay_mod, "plot_all", lambda record, out: [])
    with pytest.warns(ReplayWarning, match="ffmpeg"):
        paths = replay(d, tmp_path / "out", fmt="mp4")
    assert [p.name for p in paths] == ["landing.gif"]
    with Image.open(paths[0]) as gif:
        assert gif.n_frames == 3 * 2 + 1


def test_not_a_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = argparse.Namespace(dir=str(tmp_path), out=None, no_animation=False, format="gif")
    assert main(args) == 2
    assert "metrics.json is missing" in capsys.readouterr().err
    with pytest.raises(ValueError, match="fmt"):
        replay(tmp_path, fmt="avi")
