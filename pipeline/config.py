"""Configuration: the JSON Schema (pipeline/schema.yaml) validates, frozen dataclasses carry it.

``load_config`` is the single entry: YAML file (or dict) → schema validation with defaults
filled in → :class:`Config`. The Snakefile validates with the same schema.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

SCHEMA_PATH = Path(__file__).with_name("schema.yaml")


class ConfigError(ValueError):
    """A configuration that does not match the schema; the message says which key and why."""


@dataclass(frozen=True)
class BatchConfig:
    jobs: str = "auto"
    shard_size: int = 0
    auto_shard_above: int = 500

    def shard_size_for(self, n_meshes: int) -> int:
        """Meshes per job for a batch of ``n_meshes`` (1: one job per mesh, its chain or each stage)."""
        if self.shard_size:
            return self.shard_size
        return 200 if n_meshes > self.auto_shard_above else 1


@dataclass(frozen=True)
class LimitsConfig:
    repair_s: float = 900
    sdf_s: float = 3600
    tile_s: float = 900
    turntable_s: float = 1800
    validate_s: float = 1800
    samples_s: float = 900
    mem_mb: int = 0


@dataclass(frozen=True)
class RepairConfig:
    padding: float = 0.05
    merge_tolerance: float = 1.0e-6
    max_hole_edges: int = 200
    tetwild: bool = True
    tetwild_timeout_s: float = 300
    tetwild_edge_length: float = 0.02
    winding: bool = True
    winding_min_clear: float = 0.99
    winding_probe_distance: float = 0.01
    winding_probes: int = 20000


@dataclass(frozen=True)
class SdfConfig:
    resolution: int = 256
    band_voxels: float = 3.0
    far_min_step_voxels: float = 8.0
    engine: str = "native"
    workers: int = 0
    mem_budget_mb: int = 8192
    open_surfaces: str = "refuse"
    shell_thickness_voxels: float = 1.5


@dataclass(frozen=True)
class TileConfig:
    bits: int = 8
    vdb: bool = True


@dataclass(frozen=True)
class RenderConfig:
    frames: int = 36
    size: int = 512
    elevation: float = 20.0
    fov: float = 35.0
    mode: str = "frustum"
    ambient_occlusion: bool = True
    samples: int = 4
    outputs: tuple[str, ...] = ("png", "sheet", "gif", "heatmap")
    exr_compression: str = "zip"

    def __post_init__(self) -> None:
        object.__setattr__(self, "outputs", tuple(self.outputs))  # YAML gives a list


@dataclass(frozen=True)
class ValidateConfig:
    min_iou: float = 0.98
    max_depth_p99_voxels: float = 1.0
    max_field_error_voxels: float = 0.5
    max_sign_error_rate: float = 0.001
    samples: int = 20000
    frames: int = 12


@dataclass(frozen=True)
class SamplesConfig:
    enabled: bool = False
    near: int = 250000
    uniform: int = 25000
    sigmas: tuple[float, ...] = (0.0025, 0.00025)
    sigma_unit: str = "sphere"
    seed: int = 0
    normalization: str = "unit_sphere"
    gradients: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "sigmas", tuple(self.sigmas))  # YAML gives a list


@dataclass(frozen=True)
class DatasetConfig:
    split_train: float = 0.8
    split_val: float = 0.1


@dataclass(frozen=True)
class Config:
    inputs: tuple[str, ...] = ()
    output: str = "results"
    stop_after: str = "validate"
    batch: BatchConfig = field(default_factory=BatchConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    repair: RepairConfig = field(default_factory=RepairConfig)
    sdf: SdfConfig = field(default_factory=SdfConfig)
    tile: TileConfig = field(default_factory=TileConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    validate: ValidateConfig = field(default_factory=ValidateConfig)
    samples: SamplesConfig = field(default_factory=SamplesConfig)
    dataset: DatasetConfig = field(default_factory=DatasetConfig)

    def stage_limits(self, stage: str) -> tuple[float, int]:
        """(wall-clock seconds, resident MB) a stage may use before it is stopped."""
        return float(getattr(self.limits, f"{stage}_s")), self.limits.mem_mb or self.sdf.mem_budget_mb

    def to_dict(self) -> dict[str, Any]:
        def plain(v: Any) -> Any:  # tuples as lists: what YAML and JSON hold
            if isinstance(v, dict):
                return {k: plain(x) for k, x in v.items()}
            return [plain(x) for x in v] if isinstance(v, (list, tuple)) else v

        return plain(dataclasses.asdict(self))


_SECTIONS = {
    "batch": BatchConfig,
    "limits": LimitsConfig,
    "repair": RepairConfig,
    "sdf": SdfConfig,
    "tile": TileConfig,
    "render": RenderConfig,
    "validate": ValidateConfig,
    "samples": SamplesConfig,
    "dataset": DatasetConfig,
}


def load_schema() -> dict[str, Any]:
    with open(SCHEMA_PATH) as f:
        return yaml.safe_load(f)


def _fill_defaults(schema: dict[str, Any], data: dict[str, Any]) -> dict[str, Any]:
    """Defaults from the schema, recursively (what snakemake's ``validate(set_default=True)`` does)."""
    out = copy.deepcopy(data)
    for key, sub in schema.get("properties", {}).items():
        if key not in out and "default" in sub:
            out[key] = copy.deepcopy(sub["default"])
        if sub.get("type") == "object" and isinstance(out.get(key), dict):
            out[key] = _fill_defaults(sub, out[key])
    return out


def validate_dict(data: dict[str, Any], source: str = "config") -> dict[str, Any]:
    """Validate against the schema and return a copy with every default filled in."""
    import jsonschema

    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: the configuration must be a mapping, got {type(data).__name__}")
    schema = load_schema()
    filled = _fill_defaults(schema, data)
    errors = sorted(jsonschema.Draft202012Validator(schema).iter_errors(filled), key=str)
    if errors:
        e = errors[0]
        where = ".".join(str(p) for p in e.absolute_path) or "(top level)"
        raise ConfigError(f"{source}: {where}: {e.message}")
    return filled


def from_dict(data: dict[str, Any], source: str = "config", schema_checked: bool = False) -> Config:
    """The :class:`Config` of a mapping, validated against the schema unless
    ``schema_checked`` (a mapping the workflow wrote from a validated config, e.g. a chain
    job's: the check and its jsonschema import cost 0.2 s a job). The sections' own checks
    run either way."""
    filled = _fill_defaults(load_schema(), data) if schema_checked else validate_dict(data, source)
    kwargs: dict[str, Any] = {name: cls(**filled[name]) for name, cls in _SECTIONS.items()}
    split = kwargs["dataset"]
    if split.split_train + split.split_val > 1.0:
        raise ConfigError(f"{source}: dataset: split_train + split_val is "
                          f"{split.split_train + split.split_val:g}, over 1 (test takes the rest)")
    if filled["stop_after"] == "samples" and not kwargs["samples"].enabled:
        raise ConfigError(f"{source}: stop_after: samples needs samples.enabled: true")
    return Config(
        inputs=tuple(filled["inputs"]),
        output=filled["output"],
        stop_after=filled["stop_after"],
        **kwargs,
    )


def load_config(path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> Config:
    """Read a YAML config (or the defaults when ``path`` is None), apply ``overrides``, validate."""
    data: dict[str, Any] = {}
    source = "defaults"
    if path is not None:
        source = str(path)
        try:
            with open(path) as f:
                data = yaml.safe_load(f) or {}
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read the config: {exc.strerror}") from None
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    if overrides:
        data = _merge(data, overrides)
    return from_dict(data, source)


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def reference_markdown(schema: dict[str, Any] | None = None) -> str:
    """configs/README.md: every key of the schema — its type, default and meaning — as tables,
    one per section (``make docs`` writes it; tests/test_docs.py keeps it equal to this)."""
    schema = schema or load_schema()

    def kind(sub: dict[str, Any]) -> str:
        if "enum" in sub:
            return " \\| ".join(f"`{v}`" for v in sub["enum"])
        t = sub.get("type", "")
        if t == "array":
            items = sub.get("items", {})
            return f"list of {kind(items) if items else 'values'}"
        bounds = [f"≥ {sub['minimum']}" if "minimum" in sub else "", f"≤ {sub['maximum']}" if "maximum" in sub else "",
                  f"> {sub['exclusiveMinimum']}" if "exclusiveMinimum" in sub else "",
                  f"< {sub['exclusiveMaximum']}" if "exclusiveMaximum" in sub else "",
                  f"multiple of {sub['multipleOf']}" if "multipleOf" in sub else ""]
        extra = ", ".join(b for b in bounds if b)
        return f"{t} ({extra})" if extra else t

    def default(sub: dict[str, Any]) -> str:
        if "default" not in sub:
            return ""
        d = sub["default"]
        return "`" + (yaml.safe_dump(d, default_flow_style=True).strip().removesuffix("...").strip()
                      if not isinstance(d, str) else d or '""') + "`"

    def text(sub: dict[str, Any]) -> str:
        return " ".join(str(sub.get("description", "")).split()).replace("|", "\\|")

    lines = ["# Configuration reference", "",
             "Generated from `pipeline/schema.yaml` by `make docs` (`sdfbake.pipeline.config.reference_markdown`);",
             "edit the schema, not this page. A config file is YAML with these keys; every key is optional",
             "(its default applies) and unknown keys are refused. `configs/default.yaml` is the demo's.", "",
             "## Top level", "", "| key | type | default | meaning |", "|---|---|---|---|"]
    sections = []
    for key, sub in schema["properties"].items():
        if sub.get("type") == "object":
            sections.append((key, sub))
        else:
            lines.append(f"| `{key}` | {kind(sub)} | {default(sub)} | {text(sub)} |")
    for name, sec in sections:
        lines += ["", f"## `{name}`", ""]
        if sec.get("description"):
            lines += [text(sec), ""]
        lines += ["| key | type | default | meaning |", "|---|---|---|---|"]
        for key, sub in sec.get("properties", {}).items():
            lines.append(f"| `{name}.{key}` | {kind(sub)} | {default(sub)} | {text(sub)} |")
    return "\n".join(lines) + "\n"
