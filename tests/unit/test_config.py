"""Configuration: defaults, the paper file, every kind of refusal, overrides, digest."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from agents.config import Config, ConfigError, load_config, parse_override

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"


def _err(*overrides: str) -> str:
    with pytest.raises(ConfigError) as exc:
        load_config(overrides=list(overrides))
    return str(exc.value)


def test_defaults_load_with_the_papers_numbers(default_cfg):
    c = default_cfg
    assert c == Config()
    assert (c.scenario.followers, c.scenario.dt, c.scenario.horizon) == (6, 0.2, 20)
    assert (c.platform.radius, c.platform.r_safe, c.platform.spot_radius) == (2.5, 0.5, 1.5)
    assert (c.platform.h_s, c.platform.beta) == (2.0, 1.0)
    assert c.follower.q == [10, 10, 5, 1, 1, 1, 1, 1, 1]
    assert c.leader.q == [10, 10, 10, 1, 1, 1]
    assert (c.safety.R, c.safety.c_z, c.safety.p) == (1.0, 1.0, 0.95)
    assert c.comm.leader_heard is False
    assert c.comm.silent == [{"agent": "f1", "from_step": 10}]
    assert c.solver.name == "fatrop"


def test_paper_toml_loads_and_equals_the_defaults(default_cfg):
    cfg = load_config(PAPER)
    expected = default_cfg.to_dict()
    expected["solver"]["codegen"] = True  # the one setting the paper file adds
    assert cfg.to_dict() == expected
    assert cfg.scenario.name == "paper"


def test_missing_file_and_broken_toml_are_config_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenario\nfollowers = 3\n")
    with pytest.raises(ConfigError, match=re.escape(str(bad))):
        load_config(bad)


@pytest.mark.parametrize("override,key,allowed", [
    ("scenario.followers=0", "scenario.followers", "[1, 64]"),
    ("scenario.followers=65", "scenario.followers", "[1, 64]"),
    ("scenario.dt=2", "scenario.dt", "[0.01, 1.0]"),
    ("safety.p=0.3", "safety.p", "[0.5, 0.9999]"),
    ("scenario.seed=-1", "scenario.seed", "[0, inf]"),
    ("plant.substeps=5", "plant.substeps", "[10, 1000]"),
])
def test_out_of_range_names_key_and_range(override, key, allowed):
    msg = _err(override)
    assert msg.startswith(f"{key}:")
    assert f"allowed range {allowed}" in msg


def test_max_age_beyond_horizon_names_the_range():
    msg = _err("predictor.max_age=30")
    assert msg.startswith("predictor.max_age:") and "[0, scenario.horizon=20]" in msg


@pytest.mark.parametrize("override,key,expected", [
    ("scenario.followers=6.5", "scenario.followers", "expected an integer"),
    ("scenario.followers='six'", "scenario.followers", "expected an integer"),
    ("scenario.dt='fast'", "scenario.dt", "expected a number"),
    ("scenario.name=5", "scenario.name", "expected a string"),
    ("follower.q=3.0", "follower.q", "expected a list"),
    ("scenario=3", "scenario", "expected a table"),
])
def test_wrong_type_names_key_and_type(override, key, expected):
    msg = _err(override)
    assert msg.startswith(f"{key}:") and expected in msg


@pytest.mark.parametrize("override,key,expected", [
    ("safety.tighten=1", "safety.tighten", "expected true or false"),
    ("scenario.followers=true", "scenario.followers", "expected an integer"),
    ("scenario.dt=false", "scenario.dt", "expected a number"),
])
def test_bool_and_int_are_not_interchangeable(override, key, expected):
    msg = _err(override)
    assert msg.startswith(f"{key}:") and expected in msg


def test_unknown_key_names_it_and_the_allowed_keys():
    msg = _err("scenario.foo=1")
    assert "unknown key scenario.foo" in msg
    assert "allowed: dt, followers, horizon, max_steps, name, seed" in msg


def test_unknown_section_names_it_and_the_sections():
    msg = _err("foo.bar=1")
    assert "unknown key foo;" in msg
    for section in ("scenario", "platform", "follower", "leader", "safety", "solver",
                    "predictor", "disturbance", "comm", "plant"):
        assert section in msg


def test_unknown_key_in_file(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[platform]\nradius = 2.5\nhight = 3\n")
    with pytest.raises(ConfigError, match=r"unknown key platform\.hight; allowed: .*radius"):
        load_config(f)


def test_bad_choice_names_the_choices():
    msg = _err("solver.name=snopt")
    assert msg.startswith("solver.name:") and "'fatrop', 'ipopt'" in msg
    msg = _err("platform.assignment=random")
    assert msg.startswith("platform.assignment:") and "'opposite', 'nearest'" in msg


@pytest.mark.parametrize("override,key,n", [
    ("follower.q=[1, 2]", "follower.q", 9),
    ("leader.q=[1, 2, 3, 4, 5, 6, 7]", "leader.q", 6),
])
def test_list_of_wrong_length(override, key, n):
    msg = _err(override)
    assert msg.startswith(f"{key}:") and f"expected {n} weights, got" in msg


@pytest.mark.parametrize("q", ["[1,1,1,1,1,1,1,1,-1]", "[1,1,1,1,1,1,1,1,true]",
                               "[1,1,1,1,1,1,1,1,'a']"])
def test_list_entries_must_be_non_negative_numbers(q):
    msg = _err(f"follower.q={q}")
    assert msg.startswith("follower.q:") and "numbers >= 0" in msg


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "+inf"])
def test_non_finite_float_refused(value):
    msg = _err(f"scenario.dt={value}")
    assert msg.startswith("scenario.dt:") and "must be finite" in msg


def test_silent_entry_naming_an_unknown_agent():
    msg = _err('comm.silent=[{agent = "f9", from_step = 1}]')
    assert msg.startswith("comm.silent[0].agent:") and "'f9'" in msg
    assert "'f6'" in msg and "'leader'" in msg
    # with 8 followers f8 is known
    cfg = load_config(overrides=["scenario.followers=8",
                                 'comm.silent=[{agent = "f8", from_step = 1}]'])
    assert cfg.comm.silent[0]["agent"] == "f8"


@pytest.mark.parametrize("silent,key,expected", [
    ('[{agent = "f1", from_step = -1}]', "comm.silent[0].from_step", "integer >= 0"),
    ('[{agent = "f1", from_step = 1.5}]', "comm.silent[0].from_step", "integer >= 0"),
    ('[{agent = "f1", until_step = true}]', "comm.silent[0].until_step", "integer >= 0"),
    ('[{agent = "f1", step = 1}]', "comm.silent[0]", "allowed: agent, from_step, until_step"),
    ('[{agent = "f1"}, "f2"]', "comm.silent[1]", "agent and from_step"),
])
def test_silent_entry_errors(silent, key, expected):
    msg = _err(f"comm.silent={silent}")
    assert msg.startswith(f"{key}:") and expected in msg


def test_spot_radius_plus_r_safe_must_fit_inside_the_platform():
    msg = _err("platform.spot_radius=2.1")
    assert msg.startswith("platform.spot_radius:") and "platform.radius 2.5" in msg
    # exactly on the rim is allowed
    assert load_config(overrides=["platform.spot_radius=2.0"]).platform.spot_radius == 2.0


def test_overrides_are_parsed_as_toml_values():
    assert parse_override("scenario.followers=4") == (["scenario", "followers"], 4)
    assert parse_override("solver.tol = 1e-6") == (["solver", "tol"], 1e-6)
    assert parse_override("safety.tighten=false") == (["safety", "tighten"], False)
    assert parse_override("follower.q=[1, 2.5]") == (["follower", "q"], [1, 2.5])
    assert parse_override('scenario.name="a=b"') == (["scenario", "name"], "a=b")
    cfg = load_config(overrides=["scenario.followers=4", "safety.tighten=false",
                                 "scenario.dt=1", "predictor.meas_rate=10"])
    assert cfg.scenario.followers == 4 and cfg.safety.tighten is False
    assert cfg.scenario.dt == 1.0 and isinstance(cfg.scenario.dt, float)


def test_bare_strings_are_accepted():
    assert parse_override("solver.name=ipopt") == (["solver", "name"], "ipopt")
    assert parse_override("scenario.name=my run") == (["scenario", "name"], "my run")
    cfg = load_config(overrides=["solver.name=ipopt", "scenario.name=my run"])
    assert (cfg.solver.name, cfg.scenario.name) == ("ipopt", "my run")


@pytest.mark.parametrize("bad", ["novalue", "=3", "a..b=1", ".a=1"])
def test_malformed_override(bad):
    with pytest.raises(ConfigError, match="override"):
        parse_override(bad)


def test_override_into_a_non_table():
    with pytest.raises(ConfigError, match="name is not a table"):
        load_config(overrides=["scenario.name=x", "scenario.name.sub=1"])


def test_overrides_apply_on_top_of_the_file_and_seed_last():
    cfg = load_config(PAPER, overrides=["scenario.followers=3", "scenario.seed=4"], seed=9)
    assert cfg.scenario.followers == 3 and cfg.scenario.seed == 9
    assert cfg.platform.radius == 2.5


def test_digest_stable_and_sensitive(default_cfg):
    d = default_cfg.digest()
    assert re.fullmatch(r"[0-9a-f]{16}", d)
    assert load_config().digest() == d
    assert load_config(overrides=["scenario.seed=0"]).digest() == d  # default value spelt out
    assert load_config(overrides=["scenario.seed=1"]).digest() != d
    assert load_config(overrides=["follower.eps=0.11"]).digest() != d
    a = load_config(overrides=["scenario.seed=3", "safety.R=1.2"]).digest()
    b = load_config(overrides=["safety.R=1.2", "scenario.seed=3"]).digest()
    assert a == b != d


def test_digest_of_equal_configs_is_equal(default_cfg):
    cfg = load_config(PAPER, ["solver.codegen=false"])  # q = [10, ...] in the file, ints
    assert cfg.to_dict() == default_cfg.to_dict()
    assert cfg.digest() == default_cfg.digest()


def test_default_silent_entries_are_not_shared_between_configs():
    assert Config().comm.silent[0] is not Config().comm.silent[0]
