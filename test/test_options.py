"""One config source (dsmnet_ros.options): the leaf fields of RefinerConfig and of every backend's
options dataclass give the validation, the YAML/dotted-key loading and the ROS parameter
declarations (descriptions, ranges); DSMNetInference takes the dsmnet backend's options object."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dsmnet_ros.config import SECTIONS, TOP_LEVEL_NAMES, RefinerConfig, config_from_dict, iter_leaves
from dsmnet_ros.errors import ConfigError
from dsmnet_ros.model.options import DsmnetOptions
from dsmnet_ros.nodes.parameters import parameter_specs
from dsmnet_ros.options import check_leaf, is_leaf, ros_range
from dsmnet_ros.pipeline.backend import available_backends, backend_options_cls, make_options

BACKENDS = ["balm", "dsmnet", "gicp", "mls", "passthrough"]


def test_every_backend_option_is_a_described_leaf_and_becomes_a_parameter():
    assert sorted(available_backends()) == BACKENDS
    specs, notes = parameter_specs(RefinerConfig())
    assert not notes
    for backend in BACKENDS:
        cls = backend_options_cls(backend)
        assert cls.prefix == f"backend.{backend}"
        for f in dataclasses.fields(cls):
            assert is_leaf(f) and f.metadata["help"], f"backend.{backend}.{f.name} has no description"
            default, desc = specs[f"backend.{backend}.{f.name}"]
            assert default == f.default and type(default) is type(f.default)
            assert backend in desc.description and f.metadata["help"] in desc.description


def test_the_tree_is_walked_not_listed():
    assert SECTIONS == ("frames", "input", "sync", "keyframes", "window", "map", "output", "backend", "graph")
    assert set(TOP_LEVEL_NAMES) == {*SECTIONS, "profile"}
    names = {name for name, _, _ in iter_leaves(RefinerConfig())}
    assert {"backend.name", "profile", "graph.loop_closure", "output.publish_tf"} <= names
    # every parameter the node declares is a config key that loads back
    specs, _ = parameter_specs(RefinerConfig())
    config = config_from_dict({name: default for name, (default, _) in specs.items()})
    assert config.backend.options_for("dsmnet") == DsmnetOptions()


def _numeric_leaves():
    config = RefinerConfig()
    for name, _, f in iter_leaves(config):
        yield name, f
    for backend in BACKENDS:
        for f in dataclasses.fields(backend_options_cls(backend)):
            yield f"backend.{backend}.{f.name}", f


@pytest.mark.parametrize(("name", "f"), list(_numeric_leaves()), ids=lambda x: x if isinstance(x, str) else "")
def test_a_ros_range_is_exactly_what_validation_admits(name, f):
    """The descriptor's range (when there is one) is the validation's: its ends are accepted, a
    step outside them is not; with no range, a value past the stated bound is still rejected."""
    if isinstance(f.default, bool) or not isinstance(f.default, (int, float)):
        return
    step = 1 if isinstance(f.default, int) else 1e-9 * max(1.0, abs(f.metadata.get("hi") or 1.0))
    bounds = ros_range(f)
    if bounds is not None:
        lo, hi = bounds
        check_leaf(name, type(f.default)(lo), f)
        check_leaf(name, type(f.default)(hi), f)
        for outside in (lo - step, hi + step):
            with pytest.raises(ConfigError, match=name.replace(".", r"\.")):
                check_leaf(name, type(f.default)(outside), f)
    meta = f.metadata
    if meta.get("gt") is not None:
        with pytest.raises(ConfigError, match=name.replace(".", r"\.")):
            check_leaf(name, type(f.default)(meta["gt"]), f)
    if meta.get("zero_ok"):
        check_leaf(name, type(f.default)(0), f)
        with pytest.raises(ConfigError):
            check_leaf(name, type(f.default)(meta["lo"] - 1), f)
    check_leaf(name, f.default, f)  # every default is admissible


def test_backend_options_load_coerced_and_are_checked_by_type_and_range():
    config = config_from_dict({"backend.balm.voxel_size": 1, "backend.name": "balm"})
    options = config.backend.options_for()
    assert options.voxel_size == 1.0 and isinstance(options.voxel_size, float)
    assert make_options("gicp", {"max_iterations": np.int64(7)}).max_iterations == 7
    with pytest.raises(ConfigError, match=r"backend\.gicp\.max_iterations=2\.5 must be of type int"):
        make_options("gicp", {"max_iterations": 2.5})
    with pytest.raises(ConfigError, match=r"backend\.gicp\.downsampling_m=0\.0 must be > 0"):
        make_options("gicp", {"downsampling_m": 0.0})
    with pytest.raises(ConfigError, match=r"backend\.balm\.voxel_size=inf must be finite"):
        make_options("balm", {"voxel_size": math.inf})
    with pytest.raises(ConfigError, match=r"backend\.dsmnet\.patch_points=31 is below its minimum 32 \(or 0\)"):
        make_options("dsmnet", {"patch_points": 31})
    assert make_options("dsmnet", {"patch_points": 0}).patch_points == 0
    with pytest.raises(ConfigError, match=r"backend\.dsmnet\.device='tpu'"):
        make_options("dsmnet", {"device": "tpu"})
    assert make_options("dsmnet", {"device": "cuda:1"}).device == "cuda:1"
    with pytest.raises(ConfigError, match=r"backend\.mls\.max_neighbors \(3\) must be >= min_neighbors \(4\)"):
        make_options("mls", {"max_neighbors": 3})


def test_inference_takes_the_backend_options_object():
    torch = pytest.importorskip("torch")
    from dsmnet_ros.model.config import tiny_config
    from dsmnet_ros.model.inference import DSMNetInference
    from dsmnet_ros.model.network import DSMNet

    torch.manual_seed(0)
    options = DsmnetOptions(iterations=1, n_output=32, num_threads=1)
    model = DSMNetInference(DSMNet(tiny_config()), options)
    assert model.options is options and model.iterations == 1 and str(model.device) == "cpu"
    rng = np.random.default_rng(0)
    clouds = [(0.2 * rng.normal(size=(200, 3))).astype(np.float32) for _ in range(2)]  # one patch
    out = model.refine(clouds, np.repeat(np.eye(4)[None], 2, 0), n_fixed=1)
    assert out.points_world.shape == (32, 3)  # n_output comes from the options
    with pytest.raises(ConfigError, match=r"backend\.dsmnet\.iterations=0"):
        DSMNetInference(DSMNet(tiny_config()), DsmnetOptions(iterations=0))
    with pytest.raises(ConfigError, match=r"backend\.dsmnet\.voxel_m=0\.0 must be > 0"):
        DSMNetInference(DSMNet(tiny_config()), DsmnetOptions(voxel_m=0.0))
