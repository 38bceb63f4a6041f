"""`rdv sitl`'s pure parts (bridge/sitl.py, sim/cli/sitl.py): the homes around the start
circle, the instance numbers and ports, and the errors of bad input (no SITL needed)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from agents.config import load_config
from agents.rendezvous import start_positions
from bridge.sitl import DEFAULT_HOME, homes_at, instance_ports, instances_free, start_sitl
from sim.cli.sitl import FAILSAFE_PARAMS, TRACKING_PARAMS, _home, _params


def test_homes_sit_on_the_start_circle_about_the_reference() -> None:
    cfg = load_config()
    starts = start_positions(cfg)
    homes = homes_at([(float(p[0]), float(p[1])) for p in starts])
    lat0, lon0, alt0, hdg0 = DEFAULT_HOME
    r = 6378137.0
    for (lat, lon, alt, hdg), p in zip(homes, starts, strict=True):
        north = math.radians(lat - lat0) * r
        east = math.radians(lon - lon0) * r * math.cos(math.radians(lat0))
        assert (east, north) == pytest.approx((p[0], p[1]), abs=1e-6)
        assert (alt, hdg) == (alt0, hdg0)
    radii = [math.hypot(p[0], p[1]) for p in starts]
    np.testing.assert_allclose(radii, cfg.follower.start_radius)
    with pytest.raises(ValueError, match="lat"):
        homes_at([(0.0, 0.0)], (95.0, 0.0, 0.0, 0.0))


def test_instance_ports_and_ranges() -> None:
    assert instance_ports(2)[:4] == (5780, 5781, 5782, 5783)
    assert not instances_free(99, 2) and not instances_free(-1, 1)


def test_bad_input_names_what_is_wrong(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="LAT,LON,ALT_M,HEADING_DEG"):
        _home("1,2,3")
    assert _home(None) == DEFAULT_HOME
    assert _params(["SIM_SPEEDUP=1"], True, False) == {**FAILSAFE_PARAMS, "SIM_SPEEDUP": 1.0}
    assert _params([], False) == TRACKING_PARAMS  # the GUIDED limits by default
    with pytest.raises(ValueError, match="NAME=NUMBER"):
        _params(["FS_GCS_ENABLE"], False)
    with pytest.raises(ValueError, match="NAME=NUMBER"):
        _params(["FS_GCS_ENABLE=on"], False)
    fake = tmp_path / "arducopter"
    fake.write_text("not a program")
    with pytest.raises(ValueError, match="not an executable"):
        start_sitl(fake, 30, tmp_path / "i30")
    fake.chmod(0o755)
    with pytest.raises(ValueError, match="instance 100"):
        start_sitl(fake, 100, tmp_path / "i100")
    with pytest.raises(ValueError, match=r"copter\.parm"):
        start_sitl(fake, 30, tmp_path / "i30")
