"""The schema and the frozen dataclasses describe the same configuration."""

import dataclasses

import pytest

from sdfbake.pipeline import config as C


def _schema_defaults(schema):
    out = {}
    for key, sub in schema["properties"].items():
        if sub.get("type") == "object":
            out[key] = _schema_defaults(sub)
        else:
            out[key] = sub["default"]
    return out


def test_schema_defaults_equal_dataclass_defaults():
    schema_defaults = _schema_defaults(C.load_schema())
    code_defaults = C.Config().to_dict()
    assert schema_defaults == code_defaults


def test_every_schema_key_has_type_default_description():
    def walk(node, where):
        for key, sub in node.get("properties", {}).items():
            assert "default" in sub, f"{where}.{key} has no default"
            if sub.get("type") == "object":
                walk(sub, f"{where}.{key}")
            else:
                assert "description" in sub, f"{where}.{key} has no description"
                assert "type" in sub or "enum" in sub, f"{where}.{key} has no type"

    walk(C.load_schema(), "config")


def test_unknown_key_and_bad_value_name_the_key(tmp_path):
    bad = tmp_path / "c.yaml"
    bad.write_text("sdf:\n  resolution: 100\n")
    with pytest.raises(C.ConfigError, match="sdf.resolution"):
        C.load_config(bad)
    bad.write_text("sdf:\n  resolutoin: 128\n")
    with pytest.raises(C.ConfigError, match="resolutoin"):
        C.load_config(bad)


def test_overrides_merge_and_stay_frozen():
    cfg = C.load_config(None, {"sdf": {"resolution": 512}, "tile": {"bits": 16}})
    assert cfg.sdf.resolution == 512 and cfg.sdf.band_voxels == 3.0 and cfg.tile.bits == 16
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.sdf.resolution = 8  # type: ignore[misc]


def test_default_config_file_is_valid():
    from pathlib import Path

    cfg = C.load_config(Path(__file__).parents[1] / "configs" / "default.yaml")
    assert len(cfg.inputs) >= 8


def test_a_workflow_written_config_reads_back_the_same_without_the_schema_check():
    """A chain job reads the mapping the workflow wrote from a validated config with
    ``schema_checked=True``: the same Config, and the sections' own checks still run."""
    from pathlib import Path

    cfg = C.load_config(Path(__file__).parents[1] / "configs" / "default.yaml")
    assert C.from_dict(cfg.to_dict(), schema_checked=True) == cfg
    bad = cfg.to_dict()
    bad["dataset"] = {**bad["dataset"], "split_train": 0.9, "split_val": 0.5}
    with pytest.raises(C.ConfigError, match="split_train"):
        C.from_dict(bad, schema_checked=True)
