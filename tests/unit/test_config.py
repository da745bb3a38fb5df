"""Config: thesis defaults (Table 3.1, section 6.2), strict validation, env overrides, paths;
non-finite numbers refused in every float field, Zenoh prefixes that are key expressions, and
fuzzed files that either load or are one-line input errors (never another exception)."""

from __future__ import annotations

import math
import re
import shutil
import tempfile
import types
import typing
from pathlib import Path
from typing import Any

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from mission_service.adapters.terrain_files import BUNDLED_TERRAIN, load_terrain
from mission_service.adapters.world_files import load_world
from mission_service.config import Config, config_from_mapping, load_config
from mission_service.core.terrain import Surface
from mission_service.errors import InputError
from mission_service.mission_setup import load_mission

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
        ({"mission": {"planner": "astar"}}, "mission.planner"),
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


def test_urban_toml_plans_on_the_visibility_graph_over_its_ground_and_buildings() -> None:
    cfg = load_config(REPO / "configs" / "urban.toml", environ={})
    assert cfg.mission.planner == "visibility" and cfg.mission.obstacles is not None
    world = load_world(cfg.mission.obstacles)
    setup = load_mission(cfg)
    assert setup.route.planner == "visibility" and setup.route.bounds == world.bounds
    # the director's and the plants' ground is the surface: the roofs over the buildings
    assert isinstance(setup.terrain, Surface) and setup.terrain.blocks == world.blocks
    b = world.blocks[0]
    top = setup.terrain.height_at((b.xmin_m + b.xmax_m) / 2, (b.ymin_m + b.ymax_m) / 2)
    assert float(top) == b.zmax_m
    xmin, xmax, ymin, ymax = setup.terrain.extent_m
    bounds = world.bounds
    assert (xmin, xmax, ymin, ymax) == (bounds.xmin_m, bounds.xmax_m, bounds.ymin_m, bounds.ymax_m)
    assert setup.terrain.max_height_m == setup.terrain.min_height_m == 0.0  # flat ground
    plain = load_mission(load_config(REPO / "configs" / "default.toml", environ={}))
    assert plain.route.planner == "grid" and not isinstance(plain.terrain, Surface)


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


# --- non-finite numbers, the Zenoh prefix, malformed files, fuzz ---------------------------------


def _float_fields() -> list[tuple[str, str, Any]]:
    """Every float-valued field of every section, with a non-finite value of its shape."""
    out: list[tuple[str, str, Any]] = []
    for section, info in Config.model_fields.items():
        model = info.annotation
        assert isinstance(model, type) and issubclass(model, BaseModel)
        for name, field_info in model.model_fields.items():
            annotation = field_info.annotation
            union = typing.get_origin(annotation) in (typing.Union, types.UnionType)
            options = typing.get_args(annotation) if union else (annotation,)
            if float in options:  # float, float | None
                out += [(section, name, math.nan), (section, name, math.inf)]
            if field_info.alias in ("start", "goal", "home"):  # world [x, y] or {lat, lon}
                out.append((section, field_info.alias, [math.nan, 1.0]))
            for option in options:
                items = typing.get_args(option)
                if typing.get_origin(option) is tuple and items and all(a is float for a in items):
                    out.append((section, name, [math.nan, 1.0]))  # tuple[float, float] (| None)
    return out


FLOAT_FIELDS = _float_fields()


def test_the_float_fields_found_include_the_ones_of_the_issue() -> None:
    names = {f"{s}.{n}" for s, n, _ in FLOAT_FIELDS}
    issue = {"mission.yaw_deg", "mavlink.link_loss_s", "mpc.gamma", "mission.start"}
    assert issue | {"mission.home", "mpc.f_max", "zenoh.max_radius_m"} <= names
    assert len(names) >= 22


@pytest.mark.parametrize(("section", "name", "value"), FLOAT_FIELDS)
def test_every_float_field_refuses_nan_and_infinity(section: str, name: str, value: Any) -> None:
    with pytest.raises(InputError, match=rf"{section}\.{name}(\.0)?: Input should be a finite"):
        config_from_mapping({section: {name: value}})


@pytest.mark.parametrize(
    ("line", "field"),
    [
        ("[mission]\nyaw_deg = nan", "mission.yaw_deg"),
        ("[mavlink]\nlink_loss_s = inf", "mavlink.link_loss_s"),
        ("[mpc]\ngamma = +inf", "mpc.gamma"),
        ("[mission]\nspeed_m_s = 1e999", "mission.speed_m_s"),  # TOML reads it as infinity
        ("[mission]\ngoal = [1.0, -nan]", "mission.goal.1"),
    ],
)
def test_non_finite_toml_values_name_the_field(tmp_path: Path, line: str, field: str) -> None:
    path = _write(tmp_path / "c.toml", line + "\n")
    with pytest.raises(InputError, match=re.escape(field)):
        load_config(path, environ={})
    with pytest.raises(InputError, match=re.escape(field.removesuffix(".1"))):
        section, _, rest = line.partition("\n")
        key, _, value = rest.partition(" = ")
        env = {f"MISSION_{section.strip('[]').upper()}__{key.upper()}": value}
        load_config(_write(tmp_path / "e.toml", ""), environ=env)


@pytest.mark.parametrize(
    "prefix", ["a//b", "/fleet", "fleet/", "fle et", "", "a" * 129, "fleet/*", "fleet/$x", "@/x"]
)
def test_an_invalid_zenoh_prefix_is_refused(prefix: str) -> None:
    with pytest.raises(InputError, match=r"zenoh\.prefix"):
        config_from_mapping({"zenoh": {"prefix": prefix}})


@pytest.mark.parametrize("prefix", ["fleet", "a/b.c-d_e", "x" * 128, "org/site-2/fleet"])
def test_a_valid_zenoh_prefix_is_a_zenoh_key_expression(prefix: str) -> None:
    cfg = config_from_mapping({"zenoh": {"prefix": prefix}})
    assert str(zenoh.KeyExpr(f"{cfg.zenoh.prefix}/threats/t1")) == f"{prefix}/threats/t1"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("a = " + "[" * 100_000 + "]" * 100_000, "not valid TOML"),
        ("a = " + "{b = " * 5000 + "1" + "}" * 5000, "not valid TOML"),
        ("[mission." + ".".join(["a"] * 100_000) + "]", "more than 8 dotted parts"),
        ("[mission]\n" + ".".join(["a"] * 100_000) + " = 1", "line 2: .* 8 dotted parts"),
        ("[mission.a.b]\nc = 1", r"mission\.a: unknown key"),
        ("[mpc]\nhorizon = 1" + "0" * 5000, "not valid TOML"),
    ],
    ids=["nested-arrays", "nested-tables", "dotted-table", "dotted-key", "shallow", "huge-integer"],
)
def test_deeply_nested_or_huge_toml_is_an_input_error(
    tmp_path: Path, text: str, message: str
) -> None:
    path = _write(tmp_path / "c.toml", text)
    with pytest.raises(InputError, match=message):
        load_config(path, environ={})


def test_an_oversized_config_is_refused_before_parsing(tmp_path: Path) -> None:
    path = _write(tmp_path / "c.toml", "# " + "x" * (1 << 20) + "\n")
    with pytest.raises(InputError, match="larger than"):
        load_config(path, environ={})


def test_a_nul_in_a_path_is_an_input_error() -> None:
    with pytest.raises(InputError, match=r"mission\.terrain: a path cannot hold a NUL"):
        config_from_mapping({"mission": {"terrain": "a\0b"}}, base_dir=REPO)


def test_signing_keys_of_the_zenoh_section_resolve_against_the_config(tmp_path: Path) -> None:
    path = _write(
        tmp_path / "c.toml",
        '[zenoh]\ncommand_hmac_key_file = "k/cmd.key"\nseq_file = "state/seq"\n'
        'sender = "ops-1@ground"\nstrict_key_permissions = true\n',
    )
    z = load_config(path, environ={}).zenoh
    assert z.command_hmac_key_file == (tmp_path / "k" / "cmd.key").resolve()
    assert z.seq_file == (tmp_path / "state" / "seq").resolve()
    assert (z.sender, z.strict_key_permissions) == ("ops-1@ground", True)
    with pytest.raises(InputError, match=r"zenoh\.sender"):
        config_from_mapping({"zenoh": {"sender": "two words"}})


toml_keys = st.sampled_from(
    [n for s, n, _ in FLOAT_FIELDS] + ["id", "horizon", "url", "prefix", "listen", "terrain"]
) | st.text("abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=8)
toml_scalars = st.sampled_from(
    ["nan", "-inf", "+inf", "1e999", "0", "-1", "1.5", "true", '"x"', '""', "1979-05-27",
     "0x1F", "1" + "0" * 4400, '"a\\u0000b"', "'/etc/passwd'", '"fleet//x"']
) | st.integers().map(str) | st.floats().map(lambda v: repr(v).replace("inf", "inf"))  # fmt: skip
toml_values = st.recursive(
    toml_scalars,
    lambda kids: (
        st.lists(kids, max_size=3).map(lambda v: "[" + ", ".join(v) + "]")
        | st.lists(st.tuples(toml_keys, kids), max_size=3).map(
            lambda kv: "{" + ", ".join(f"{k} = {v}" for k, v in kv) + "}"
        )
    ),
    max_leaves=10,
)
toml_documents = st.lists(
    st.tuples(
        st.sampled_from([*Config.model_fields, "other", "mission.sub"]),
        st.lists(st.tuples(toml_keys, toml_values), max_size=4),
    ),
    max_size=4,
).map(
    lambda sections: "\n".join(
        f"[{name}]\n" + "\n".join(f"{k} = {v}" for k, v in pairs) for name, pairs in sections
    )
)
DEFAULT_TOML = (REPO / "configs" / "default.toml").read_bytes()


def _load_or_input_error(path: Path, content: bytes, environ: dict[str, str]) -> None:
    path.write_bytes(content)
    try:
        cfg = load_config(path, environ=environ)
    except InputError as err:
        assert "\n" not in str(err).strip()
        return
    assert isinstance(cfg, Config)


@given(toml_documents, st.dictionaries(st.sampled_from(["MISSION_MPC__GAMMA",
       "MISSION_MISSION__START", "MISSION_ZENOH__PREFIX", "MISSION_X__Y"]), toml_values,
       max_size=2))  # fmt: skip
@settings(max_examples=300, deadline=None)
def test_fuzzed_toml_loads_or_is_an_input_error(text: str, environ: dict[str, str]) -> None:
    _load_or_input_error(FUZZ_DIR / "c.toml", text.encode(), environ)


@given(st.integers(0, len(DEFAULT_TOML)), st.binary(max_size=40), st.integers(0, 40))
@settings(max_examples=300, deadline=None)
def test_a_mutated_default_config_loads_or_is_an_input_error(
    at: int, insert: bytes, cut: int
) -> None:
    content = DEFAULT_TOML[:at] + insert + DEFAULT_TOML[at + cut :]
    _load_or_input_error(FUZZ_DIR / "default.toml", content, {})


FUZZ_DIR = Path(tempfile.mkdtemp(prefix="config-fuzz-"))
shutil.copytree(REPO / "mission_service" / "data", FUZZ_DIR / "mission_service" / "data")
