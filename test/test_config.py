"""The typed config tree: defaults, YAML (plain and ros__parameters), dotted names, validation."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from dsmnet_ros.config import RefinerConfig, apply_flat, config_from_dict, flatten, load_config, to_flat
from dsmnet_ros.errors import ConfigError, InputFileError

REPO = Path(__file__).resolve().parents[1]


def test_shipped_yaml_equals_the_dataclass_defaults():
    loaded = load_config(REPO / "config" / "refiner.yaml")
    defaults = RefinerConfig().validate()
    assert to_flat(loaded, backends=["gicp", "passthrough"]) == to_flat(defaults, backends=["gicp", "passthrough"])
    assert loaded.backend.name == "gicp"


def test_plain_and_ros_parameter_forms_give_the_same_config(tmp_path):
    plain = tmp_path / "plain.yaml"
    plain.write_text("window:\n  size: 7\n  stride: 3\nbackend:\n  name: passthrough\n"
                     "  passthrough:\n    voxel_size_m: 0.2\n")
    ros = tmp_path / "ros.yaml"
    ros.write_text("refiner:\n  ros__parameters:\n    window:\n      size: 7\n      stride: 3\n"
                   "    backend:\n      name: passthrough\n      passthrough:\n        voxel_size_m: 0.2\n")
    a, b = load_config(plain), load_config(ros)
    assert to_flat(a) == to_flat(b)
    assert a.window.size == 7 and a.window.stride == 3
    assert a.backend.options_for().voxel_size_m == 0.2


def test_dotted_names_round_trip():
    config = RefinerConfig()
    config.keyframes.min_translation_m = 0.25
    config.backend.name = "gicp"
    config.backend.options["gicp"] = {"max_iterations": 7}
    flat = to_flat(config.validate())
    assert flat["keyframes.min_translation_m"] == 0.25
    assert flat["backend.gicp.max_iterations"] == 7
    rebuilt = config_from_dict(flat)
    assert to_flat(rebuilt) == flat
    assert flatten({"a": {"b": 1, "c": {"d": 2}}}) == {"a.b": 1, "a.c.d": 2}


def test_int_is_accepted_for_a_float_field():
    config = config_from_dict({"map": {"voxel_size_m": 1}})
    assert isinstance(config.map.voxel_size_m, float) and config.map.voxel_size_m == 1.0


@pytest.mark.parametrize(("values", "needle"), [
    ({"window.size": 0}, "window.size=0"),
    ({"window.size": 3, "window.stride": 4}, "window.stride=4"),
    ({"keyframes.voxel_size_m": -1.0}, "keyframes.voxel_size_m=-1.0"),
    ({"input.reliability": "sometimes"}, "input.reliability='sometimes'"),
    ({"input.deskew": "yes"}, "input.deskew='yes'"),
    ({"window.size": True}, "window.size=True"),
    ({"backend.name": "magic"}, "backend.name='magic'"),
    ({"backend.gicp.max_iterations": 0}, "backend.gicp.max_iterations=0"),
    ({"backend.gicp.no_such_option": 1}, "no_such_option"),
    ({"window.colour": 1}, "window.colour"),
    ({"nosection.x": 1}, "nosection.x"),
    ({"frames.map_frame": "/map"}, "frames.map_frame='/map'"),
    ({"frames.odom_frame": "odom frame"}, "frames.odom_frame='odom frame'"),
    ({"frames.map_frame": ""}, "frames.map_frame is empty"),
    ({"frames.map_frame": "odom"}, "frames.map_frame and frames.odom_frame are both 'odom'"),
])
def test_invalid_values_raise_config_error_naming_the_field(values, needle):
    with pytest.raises(ConfigError, match=needle.replace("(", r"\(").replace(".", r"\.")):
        config_from_dict(values)


def test_one_frame_for_map_and_odom_is_fine_without_tf():
    config = config_from_dict({"frames.map_frame": "odom", "output.publish_tf": False})
    assert config.frames.map_frame == config.frames.odom_frame == "odom"


def test_missing_and_broken_files_raise_input_file_error(tmp_path):
    with pytest.raises(InputFileError, match="does not exist"):
        load_config(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("window: [unclosed\n")
    with pytest.raises(InputFileError, match="not valid YAML"):
        load_config(bad)


def test_every_leaf_has_a_description():
    config = RefinerConfig()
    for section in ("frames", "input", "sync", "keyframes", "window", "map", "output"):
        for f in dataclasses.fields(getattr(config, section)):
            assert f.metadata.get("help"), f"{section}.{f.name} has no description"


def test_apply_flat_leaves_validation_to_validate():
    config = apply_flat(RefinerConfig(), {"window.size": 500})
    assert config.window.size == 500
    with pytest.raises(ConfigError, match="above its maximum"):
        config.validate()
