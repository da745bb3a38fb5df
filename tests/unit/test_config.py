"""Config: thesis defaults (Table 3.1, section 6.2), strict validation, env overrides, paths."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest

from mission_service.adapters.terrain_files import BUNDLED_TERRAIN, load_terrain
from mission_service.config import Config, config_from_mapping, load_config
from mission_service.errors import InputError

REPO = Path(__file__).resolve().parents[2]
G = 9.80665


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


def test_defaults_are_table_3_1_and_section_6_2() -> None:
    cfg = Config()
    assert cfg.mpc.f_min == 5.0
    assert cfg.mpc.acc_max == 20.0
    assert cfg.mpc.jerk_max == 70.0
    assert cfg.mpc.horizon == 5
    assert cfg.mpc.gamma == 0.001
    assert cfg.mission.speed_m_s == 2.0
    assert cfg.mpc.omega_max == 20.0
    assert cfg.mission.threat_margin_m == 1.0
    assert cfg.mavlink.connect_timeout_s == 30.0
    assert cfg.mavlink.url == "udpin:127.0.0.1:14540"
    assert cfg.mission.home_xy == cfg.mission.start


@pytest.mark.parametrize("hover", [0.3, 0.5, 0.8])
def test_f_max_defaults_to_g_over_hover_thrust(hover: float) -> None:
    cfg = config_from_mapping({"vehicle": {"hover_thrust": hover}})
    assert cfg.f_max_m_s2 == pytest.approx(G / hover, rel=1e-12)
    explicit = config_from_mapping({"vehicle": {"hover_thrust": hover}, "mpc": {"f_max": 15.0}})
    assert explicit.f_max_m_s2 == 15.0


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"bogus_section": {"a": 1}}, "bogus_section"),
        ({"mpc": {"horizn": 5}}, "mpc.horizn"),
        ({"mission": {"speed": 2.0}}, "mission.speed"),
    ],
)
def test_unknown_key_names_the_field(data: dict[str, Any], field: str) -> None:
    with pytest.raises(InputError, match=re.escape(field) + ": unknown key"):
        config_from_mapping(data)


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"mission": {"speed_m_s": "fast"}}, "mission.speed_m_s"),
        ({"mpc": {"horizon": "five"}}, "mpc.horizon"),
        ({"mission": {"start": "here"}}, "mission.start"),
        ({"mavlink": {"autopilot": "betaflight"}}, "mavlink.autopilot"),
        ({"vehicle": {"id": 7}}, "vehicle.id"),
    ],
)
def test_wrong_type_names_the_field(data: dict[str, Any], field: str) -> None:
    with pytest.raises(InputError, match=re.escape(field)):
        config_from_mapping(data)


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"mpc": {"gamma": -0.001}}, "mpc.gamma"),
        ({"mpc": {"horizon": 0}}, "mpc.horizon"),
        ({"vehicle": {"hover_thrust": 0.0}}, "vehicle.hover_thrust"),
        ({"vehicle": {"hover_thrust": 1.0}}, "vehicle.hover_thrust"),
        ({"mission": {"speed_m_s": 0.0}}, "mission.speed_m_s"),
        ({"mission": {"alpha": -1.0}}, "mission.alpha"),
    ],
)
def test_out_of_range_is_rejected(data: dict[str, Any], field: str) -> None:
    with pytest.raises(InputError, match=re.escape(field)):
        config_from_mapping(data)


def test_thrust_bounds_that_cannot_hover_are_rejected() -> None:
    # f_min above g: the vehicle could never descend at hover thrust.
    with pytest.raises(InputError, match="f_min < g < f_max"):
        config_from_mapping({"mpc": {"f_min": 10.0}})
    with pytest.raises(InputError, match="f_min < g < f_max"):
        config_from_mapping({"mpc": {"f_max": 9.0}})


def test_non_finite_start_is_rejected() -> None:
    with pytest.raises(InputError, match=r"mission\.start"):
        config_from_mapping({"mission": {"start": [float("nan"), 1.0]}})


def test_environment_overrides_a_key(tmp_path: Path) -> None:
    path = _write(tmp_path / "c.toml", "[mission]\nspeed_m_s = 2.0\n")
    cfg = load_config(path, environ={"MISSION_MISSION__SPEED_M_S": "5", "HOME": "/x"})
    assert cfg.mission.speed_m_s == 5.0
    cfg = load_config(path, environ={"MISSION_MISSION__START": "[1, 2]"})
    assert cfg.mission.start == (1.0, 2.0)
    assert load_config(path, environ={}).mission.speed_m_s == 2.0


def test_environment_override_is_validated(tmp_path: Path) -> None:
    path = _write(tmp_path / "c.toml", "")
    with pytest.raises(InputError, match=r"mpc\.horizon"):
        load_config(path, environ={"MISSION_MPC__HORIZON": "0"})
    with pytest.raises(InputError, match=r"mpc\.nope: unknown key"):
        load_config(path, environ={"MISSION_MPC__NOPE": "1"})


def test_relative_paths_resolve_against_the_config_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = _write(
        tmp_path / "sub" / "c.toml",
        '[mission]\nterrain = "maps/t.npz"\nobstacles = "../w.json"\n',
    )
    monkeypatch.chdir(REPO)  # anywhere but the config's folder
    cfg = load_config(path, environ={})
    assert cfg.mission.terrain == (tmp_path / "sub" / "maps" / "t.npz").resolve()
    assert cfg.mission.obstacles == (tmp_path / "w.json").resolve()


def test_absolute_path_is_kept(tmp_path: Path) -> None:
    target = tmp_path / "elsewhere" / "t.npz"
    path = _write(tmp_path / "c.toml", f'[mission]\nterrain = "{target}"\n')
    assert load_config(path, environ={}).mission.terrain == target


def test_default_toml_loads_and_names_the_bundled_terrain() -> None:
    cfg = load_config(REPO / "configs" / "default.toml", environ={})
    assert cfg.mission.terrain == BUNDLED_TERRAIN.resolve()
    terrain = load_terrain(cfg.mission.terrain)
    assert (terrain.nx, terrain.ny) == (50, 50)
    assert cfg.mpc.gamma == 0.001 and cfg.mpc.horizon == 5
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7447",)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"[mission\nspeed_m_s = 2\n", "not valid TOML"),
        (b"\xff\xfe\x00binary\x00", "not UTF-8"),
    ],
)
def test_unreadable_config_is_an_input_error(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "c.toml"
    path.write_bytes(content)
    with pytest.raises(InputError, match=message):
        load_config(path, environ={})


def test_missing_config_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="cannot read config"):
        load_config(tmp_path / "absent.toml", environ={})
