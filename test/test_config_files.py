"""The shipped config files load through the one config base, the files that document defaults
agree with the dataclasses, and every config class describes and checks its fields."""

from __future__ import annotations

import dataclasses
import importlib
import typing
from pathlib import Path

import pytest
import yaml

from nr_reloc.config import Config, ConfigError

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config"

# Importing these modules defines every config class of the library.
CONFIG_MODULES = ("nr_reloc.pipeline", "nr_reloc.mapping", "nr_reloc.baseline", "nr_reloc.bags.replay",
                  "nr_reloc.routing", "nr_reloc.training.config", "nr_reloc.calibration", "nr_reloc.confidence",
                  "nr_reloc.consistency", "nr_reloc.partition", "nr_reloc.scene", "nr_reloc.leaves",
                  "nr_reloc.ransac", "nr_reloc.refine.config")
for _m in CONFIG_MODULES:
    importlib.import_module(_m)


def _all_subclasses(cls: type) -> list[type]:
    out = []
    for sub in cls.__subclasses__():
        out += [sub, *_all_subclasses(sub)]
    return out


CLASSES = sorted({c for c in _all_subclasses(Config) if c.__module__.startswith("nr_reloc.")}, key=lambda c: c.__name__)
IDS = [c.__name__ for c in CLASSES]


def _class(name: str) -> type:
    return next(c for c in CLASSES if c.__name__ == name)


def _leaves(doc: dict, prefix: str = ""):
    """(dotted key, value) of every non-mapping value of a YAML mapping; an empty mapping is a value."""
    for k, v in doc.items():
        if isinstance(v, dict) and v:
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield prefix + k, v


def _get(d: dict, dotted: str):
    for k in dotted.split("."):
        d = d[k]
    return d


def _commented_relocalizer_block(path: Path) -> dict:
    """The commented-out ``relocalizer:`` example of a node parameters file, uncommented and parsed."""
    lines = path.read_text().splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.strip() == "# relocalizer:")
    indent = lines[start].index("#")
    block = []
    for ln in lines[start:]:
        if not ln.strip().startswith("#") or ln.index("#") != indent:
            break
        block.append(ln[indent + 2:])
    return yaml.safe_load("\n".join(block))["relocalizer"]


#: files that document the shipped defaults: every value they give is the dataclass default
DEFAULTS_FILES = [("relocalizer.yaml", "RelocalizerConfig"), ("map_cpu.yaml", "MapBuildConfig")]
#: files that are presets: they load, and hold what they say
PRESET_FILES = [("map_demo.yaml", "MapBuildConfig")]


def test_every_config_class_is_found():
    names = set(IDS)
    assert {"RelocalizerConfig", "MapBuildConfig", "PoseRefinerConfig", "TrainingConfig", "ReplayConfig",
            "CovarianceCalibration", "BaselineConfig", "RoutingNetworkConfig"} <= names
    assert len(CLASSES) >= 15


@pytest.mark.parametrize("file,cls_name", DEFAULTS_FILES)
def test_files_documenting_defaults_hold_the_defaults(file, cls_name):
    cls = _class(cls_name)
    path = CONFIG / file
    assert isinstance(cls.from_yaml(path), cls)
    defaults = cls().to_dict()
    doc = yaml.safe_load(path.read_text())
    documented = list(_leaves(doc))
    assert documented
    drift = [(key, value, _get(defaults, key)) for key, value in documented if value != _get(defaults, key)]
    assert not drift, f"{file} documents values that are not the defaults (key, documented, default): {drift}"
    assert cls.from_yaml(path) == cls()


def test_node_parameters_file_documents_the_relocalizer_defaults():
    doc = _commented_relocalizer_block(CONFIG / "reloc_node.yaml")
    defaults = _class("RelocalizerConfig")().to_dict()
    drift = [(key, value, _get(defaults, key)) for key, value in _leaves(doc) if value != _get(defaults, key)]
    assert not drift, f"reloc_node.yaml's relocalizer example differs from the defaults: {drift}"
    _class("RelocalizerConfig").from_dict(doc)


@pytest.mark.parametrize("file,cls_name", PRESET_FILES)
def test_preset_files_load_and_hold_what_they_say(file, cls_name):
    cls = _class(cls_name)
    path = CONFIG / file
    loaded = cls.from_yaml(path).to_dict()
    for key, value in _leaves(yaml.safe_load(path.read_text())):
        assert _get(loaded, key) == value, key


@pytest.mark.parametrize("cls", CLASSES, ids=IDS)
def test_every_field_has_a_description(cls):
    for f in dataclasses.fields(cls):
        text = f.metadata.get("description", "")
        assert isinstance(text, str) and text.strip(), f"{cls.__name__}.{f.name} has no description"
        assert "\n" not in text, f"{cls.__name__}.{f.name}: a description is one line"


@pytest.mark.parametrize("cls", CLASSES, ids=IDS)
def test_defaults_are_valid_and_round_trip(cls):
    default = cls()
    assert cls.from_dict(default.to_dict()) == default
    assert cls.from_dict(None) == default and cls.from_dict({}) == default


_WRONG = {int: "x", float: "x", str: 5, bool: "yes"}


def _simple_field(cls: type, want_rule: bool):
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        if kind not in _WRONG:
            continue
        m = f.metadata
        has_rule = any(m.get(k) is not None for k in ("ge", "gt", "le", "lt", "choices"))
        if not want_rule or has_rule:
            return f, kind
    return None, None


def _out_of_range(f: dataclasses.Field, kind: type):
    m = f.metadata
    if m.get("choices") is not None:
        return "not-one-of-the-choices"
    if m.get("ge") is not None:
        return m["ge"] - 1
    if m.get("gt") is not None:
        return m["gt"] if kind is int else m["gt"] - 0.5
    if m.get("le") is not None:
        return m["le"] + 1
    return m["lt"]


@pytest.mark.parametrize("cls", CLASSES, ids=IDS)
def test_a_bad_type_is_refused_naming_the_field(cls):
    f, kind = _simple_field(cls, want_rule=False)
    assert f is not None, f"{cls.__name__} has no plain int / float / str / bool field"
    with pytest.raises(ConfigError, match=f.name):
        cls.from_dict({f.name: _WRONG[kind]})
    with pytest.raises(ConfigError, match=f"{cls.__name__}.{f.name}"):
        cls(**{f.name: _WRONG[kind]})


@pytest.mark.parametrize("cls", CLASSES, ids=IDS)
def test_an_out_of_range_value_is_refused_naming_the_field(cls):
    f, kind = _simple_field(cls, want_rule=True)
    assert f is not None, f"{cls.__name__} has no field with a range or choices"
    with pytest.raises(ConfigError, match=f.name):
        cls.from_dict({f.name: _out_of_range(f, kind)})


@pytest.mark.parametrize("cls", CLASSES, ids=IDS)
def test_an_unknown_key_is_refused_naming_it_and_the_valid_keys(cls):
    with pytest.raises(ConfigError, match="no_such_option") as e:
        cls.from_dict({"no_such_option": 1})
    assert dataclasses.fields(cls)[0].name in str(e.value)


def test_type_rules():
    from nr_reloc.pipeline import RelocalizerConfig
    from nr_reloc.refine.config import PoseRefinerConfig

    cfg = RelocalizerConfig.from_dict({"covariance_floor_m": 1, "refine": {"o3d_iterations": [1, 2, 3]},
                                       "routing": {"outlier_threshold": None}})
    assert cfg.covariance_floor_m == 1 and cfg.refine.o3d_iterations == (1, 2, 3)  # ints accepted as floats
    assert PoseRefinerConfig(o3d_iterations=[1, 2, 3]).o3d_iterations == (1, 2, 3)  # lists become tuples
    with pytest.raises(ConfigError, match="min_ransac_inliers must be an integer"):
        RelocalizerConfig(min_ransac_inliers=True)  # bool is not an int
    with pytest.raises(ConfigError, match="use_refinement must be true or false"):
        RelocalizerConfig(use_refinement=1)
    with pytest.raises(ConfigError, match=r"refine\.o3d_iterations\[1\] must be an integer"):
        RelocalizerConfig.from_dict({"refine": {"o3d_iterations": [1, 2.5, 3]}})
    with pytest.raises(ConfigError, match="refine must be a PoseRefinerConfig"):
        RelocalizerConfig(refine={"backend": "kiss"})
    with pytest.raises(ConfigError, match="'refine' must be a mapping"):
        RelocalizerConfig.from_dict({"refine": 3})
    # a nested config changed after construction is checked again where it is used
    bad = PoseRefinerConfig()
    bad.min_fitness = float("nan")
    with pytest.raises(ConfigError, match=r"RelocalizerConfig\.refine\.min_fitness must be a finite number"):
        RelocalizerConfig(refine=bad)
