"""Unit tests for sim.analysis.plots (synthetic record, no solver)."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from sim.analysis.plots import hc_values, pair_distances, plot_all

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
EXPECTED_FILES = (
    "snapshots_3d.png",
    "top_view.png",
    "pair_distances.png",
    "hc_margins.png",
    "lambda_P.png",
    "solve_times.png",
)


def make_record(m: int = 3, s: int = 12, n: int = 5, substeps: int = 10) -> dict[str, np.ndarray]:
    """Synthetic run: the boat sails east at 1 m/s; followers start on a circle of radius 5
    at z = 10 and fly straight to their (moving) spots, landing at step s - 2."""
    dt = 0.2
    r_safe, r_platform = 0.5, 2.5
    k_fine = s * substeps + 1
    t = np.arange(s + 1) * dt
    fine_t = np.arange(k_fine) * dt / substeps
    boat_speed = 1.0

    def platform(tt: np.ndarray) -> np.ndarray:
        return np.stack([boat_speed * tt, np.zeros_like(tt), np.zeros_like(tt)], axis=-1)

    ang = 2.0 * np.pi * np.arange(1, m + 1) / m
    spots = np.stack(
        [3 * r_safe * np.cos(ang + np.pi), 3 * r_safe * np.sin(ang + np.pi), np.zeros(m)], axis=-1
    )
    start = np.stack([5 * np.cos(ang), 5 * np.sin(ang), np.full(m, 10.0)], axis=-1)
    t_land = (s - 2) * dt

    def positions(tt: np.ndarray) -> np.ndarray:
        a = np.clip(tt / t_land, 0.0, 1.0)[:, None, None]
        goal = platform(tt)[:, None, :] + spots[None]
        return (1 - a) * start[None] + a * goal

    fine_p = positions(fine_t)
    fine_pl = platform(fine_t)
    p = positions(t)
    v = np.gradient(p, dt, axis=0)
    x = np.zeros((s + 1, m, 9))
    x[..., :3] = p
    x[..., 3:6] = v
    xl = np.zeros((s + 1, 6))
    xl[:, 0] = boat_speed * t
    xl[:, 3] = boat_speed
    landed = np.zeros((s + 1, m), dtype=bool)
    landed[s - 2 :] = True

    plans = np.full((s, m, n + 1, 9), np.nan)
    for k in range(s):
        tt = t[k] + np.arange(n + 1) * dt
        plans[k, :, :, :3] = np.swapaxes(positions(tt), 0, 1)
    plans[landed[:s]] = np.nan  # no solve after landing
    plans[4, m - 1] = np.nan  # one failed solve

    rng = np.random.default_rng(0)
    solve_ms = rng.lognormal(mean=np.log(30.0), sigma=0.4, size=(s, m))
    solve_ms[landed[:s]] = np.nan
    solve_ms[4, m - 1] = np.nan
    lam_p = 0.01 + 0.004 * np.arange(s)[:, None] * np.ones((1, m)) + 0.002 * np.arange(m)
    lam_p[landed[:s]] = np.nan

    return {
        "dt": np.array(dt),
        "substeps": np.array(substeps),
        "horizon": np.array(n),
        "R": np.array(1.0),
        "r_platform": np.array(r_platform),
        "r_safe": np.array(r_safe),
        "h_s": np.array(2.0),
        "beta": np.array(1.0),
        "theorem2_bound": np.array(0.167),
        "eps": np.array(0.1),
        "names": np.array([f"f{i + 1}" for i in range(m)]),
        "spots": spots,
        "t": t,
        "x": x,
        "xl": xl,
        "fine_t": fine_t,
        "fine_p": fine_p,
        "fine_pl": fine_pl,
        "plans": plans,
        "landed": landed,
        "solve_ms": solve_ms,
        "lam_P": lam_p,
    }


def _assert_pngs(paths: list[Path], out: Path) -> None:
    assert [pth.name for pth in paths] == list(EXPECTED_FILES)
    for pth in paths:
        assert pth.parent == out
        assert pth.is_file()
        assert pth.read_bytes()[:8] == PNG_MAGIC
        assert pth.stat().st_size > 10_000, pth.name


def test_plot_all_writes_six_pngs(tmp_path: Path) -> None:
    out = tmp_path / "figs"  # does not exist yet
    paths = plot_all(make_record(), out)
    _assert_pngs(paths, out)


def test_plot_all_via_npz_roundtrip(tmp_path: Path) -> None:
    np.savez(tmp_path / "record.npz", **make_record(m=4, s=30))
    record = dict(np.load(tmp_path / "record.npz"))
    _assert_pngs(plot_all(record, tmp_path), tmp_path)


def test_plot_all_single_follower_and_no_solves(tmp_path: Path) -> None:
    rec = make_record(m=1, s=6)
    rec["solve_ms"][:] = np.nan
    rec["lam_P"][:] = np.nan
    rec["plans"][:] = np.nan
    paths = plot_all(rec, tmp_path)
    assert [pth.name for pth in paths] == list(EXPECTED_FILES)
    assert all(pth.read_bytes()[:8] == PNG_MAGIC for pth in paths)


def test_pair_distances_hand_computed() -> None:
    p = np.array(
        [
            [[0.0, 0.0, 0.0], [3.0, 4.0, 0.0], [0.0, 0.0, 2.0]],
            [[1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [1.0, 2.0, 3.0]],
        ]
    )
    d = pair_distances(p)
    assert d.shape == (2, 3)
    # combinations order: (0,1), (0,2), (1,2)
    np.testing.assert_allclose(d[0], [5.0, 2.0, math.sqrt(9 + 16 + 4)])
    np.testing.assert_allclose(d[1], [0.0, math.sqrt(5.0), math.sqrt(5.0)])


def test_pair_distances_column_order_matches_combinations() -> None:
    m = 5
    # follower i sits at x = 10**i, so |p_i - p_j| identifies the pair uniquely
    p = np.zeros((1, m, 3))
    p[0, :, 0] = 10.0 ** np.arange(m)
    d = pair_distances(p)
    expected = [10.0**j - 10.0**i for i, j in itertools.combinations(range(m), 2)]
    np.testing.assert_allclose(d[0], expected)


def test_pair_distances_single_follower() -> None:
    assert pair_distances(np.zeros((7, 1, 3))).shape == (7, 0)


@pytest.mark.parametrize(("h_s", "beta", "r"), [(2.0, 1.0, 2.5), (1.5, 0.5, 1.0)])
def test_hc_values_hand_computed(h_s: float, beta: float, r: float) -> None:
    centre = np.array([[4.0, -3.0, 0.0]])
    pts = np.array(
        [
            [
                [4.0, -3.0, 0.0],  # at the centre, height 0
                [104.0, -3.0, 2.0],  # far away at z = 2
                [4.0 + r, -3.0, 1.0],  # on the platform rim: sigmoid = 1/2
                [4.0, -2.0, 5.0],  # 1 m from the centre
            ]
        ]
    )
    hc = hc_values(pts, centre, h_s, beta, r)
    assert hc.shape == (1, 4)
    assert hc[0, 0] == pytest.approx(-h_s / (1.0 + math.exp(beta * r**2)))
    assert hc[0, 1] == pytest.approx(2.0 - h_s, abs=1e-9)
    assert hc[0, 2] == pytest.approx(1.0 - h_s / 2.0)
    assert hc[0, 3] == pytest.approx(5.0 - h_s / (1.0 + math.exp(-beta * (1.0 - r**2))))


def test_hc_values_paper_numbers() -> None:
    # h_s = 2, beta = 1, r = 2.5: centre at height 0 and far away at z = 2
    pts = np.array([[[0.0, 0.0, 0.0], [50.0, 50.0, 2.0]]])
    hc = hc_values(pts, np.zeros((1, 3)), 2.0, 1.0, 2.5)
    assert hc[0, 0] == pytest.approx(-2.0 / (1.0 + math.exp(6.25)))
    assert hc[0, 1] == pytest.approx(0.0, abs=1e-12)


def test_hc_values_uses_platform_per_sample() -> None:
    # same follower position, platform moves away: h_C rises from the in-funnel value to p_z
    p = np.zeros((2, 1, 3))
    p[:, 0, 2] = 1.0
    pl = np.array([[0.0, 0.0, 0.0], [30.0, 0.0, 0.0]])
    hc = hc_values(p, pl, 2.0, 1.0, 2.5)
    assert hc.shape == (2, 1)
    assert hc[0, 0] == pytest.approx(1.0 - 2.0 / (1.0 + math.exp(6.25)))
    assert hc[1, 0] == pytest.approx(1.0 - 2.0, abs=1e-12)
