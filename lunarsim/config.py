"""Scenario configuration: one frozen pydantic tree composed of the packages' sections.

YAML files may pull in others with a top-level ``include:`` (a path or a list of paths,
relative to the including file); included trees are deep-merged in order and the including
file wins. Command-line overrides ``--set a.b.c=VALUE`` are applied last; VALUE is parsed as
YAML (``--set camera.fov_deg=45``, ``--set output.layers=[range,normal]``).

Every mistake becomes one :class:`~lunarsim.errors.ConfigError` naming the file, the field
path, the bad value and what is accepted.
"""

from __future__ import annotations

import copy
import logging
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, Field, ValidationError, model_validator

from lunarsim.datasets.config import MAX_BLUR_IMAGE_FRACTION, OutputConfig, TrajectoryConfig
from lunarsim.nav.config import NavConfig
from lunarsim.render.config import CameraConfig, IlluminationConfig, RenderConfig
from lunarsim.terrain.config import TerrainConfig

from .errors import ConfigError
from .frames import MOON, Body
from .schema import Section

SCHEMA_VERSION = 1

log = logging.getLogger(__name__)


class BodyConfig(Section):
    """The central body (a reference sphere). Defaults: the Moon (REFERENCE.md)."""

    name: str = MOON.name
    radius_m: float = Field(MOON.radius_m, gt=0.0)
    gm_m3_s2: float = Field(MOON.gm_m3_s2, gt=0.0)
    j2: float = Field(MOON.j2, ge=0.0, lt=0.1)
    surface_gravity_m_s2: float = Field(MOON.surface_gravity_m_s2, gt=0.0)

    def body(self) -> Body:
        """The :class:`lunarsim.frames.Body` this section describes."""
        return Body(**self.model_dump())


class Scenario(Section):
    """A complete, validated lunarsim scenario (SI units inside)."""

    schema_version: typing.Literal[1] = SCHEMA_VERSION
    name: str = "scenario"
    seed: int = Field(0, ge=0, le=2**63 - 1)
    """Root seed; every random stream derives from it (lunarsim.rng)."""
    body: BodyConfig = Field(default_factory=BodyConfig)
    terrain: TerrainConfig = Field(default_factory=TerrainConfig)
    illumination: IlluminationConfig = Field(default_factory=IlluminationConfig)
    camera: CameraConfig = Field(default_factory=CameraConfig)
    render: RenderConfig = Field(default_factory=RenderConfig)
    trajectory: TrajectoryConfig = Field(default_factory=TrajectoryConfig)
    output: OutputConfig = Field(default_factory=OutputConfig)
    nav: NavConfig = Field(default_factory=NavConfig)

    @model_validator(mode="after")
    def _exposure_fits_frame_period(self):
        longest = self.max_exposure_s
        period = 1.0 / self.trajectory.images.frame_rate_hz
        if longest >= period:
            raise ValueError(
                f"camera.sensor exposure {longest!r} s must be shorter than the frame period "
                f"1 / trajectory.images.frame_rate_hz = {period!r} s"
            )
        return self

    @model_validator(mode="after")
    def _blur_fits_patch_margin(self):
        blur = self.trajectory.images.blur
        limit = MAX_BLUR_IMAGE_FRACTION * min(self.camera.width_px, self.camera.height_px)
        for name in ("translation_blur_px", "rotation_blur_px", "zoom_blur_px"):
            value = getattr(blur, name)
            if value > limit:
                raise ValueError(
                    f"trajectory.images.blur.{name} = {value!r}: expected at most "
                    f"{MAX_BLUR_IMAGE_FRACTION:g} x the smaller image side ({limit:g} px for "
                    f"camera {self.camera.width_px} x {self.camera.height_px} px)"
                )
        return self

    @property
    def max_exposure_s(self) -> float:
        """The longest exposure the camera may use [s] (fixed, or the auto-exposure maximum)."""
        s = self.camera.sensor
        return s.auto_exposure.max_exposure_s if s.exposure_mode == "auto" else s.exposure_s


# --------------------------------------------------------------------------- YAML reading


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, but a key given twice in one mapping is an error (PyYAML keeps
    the last one silently, so a typo'd copy of a section would win unnoticed)."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            first: dict[Any, int] = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue  # `<<: *anchor` merges may be overridden by explicit keys
                key = self.construct_object(key_node, deep=True)
                try:
                    seen = key in first
                except TypeError:  # unhashable key: let PyYAML report it
                    continue
                if seen:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"duplicate key {key!r} (first given at line {first[key] + 1})",
                        key_node.start_mark,
                    )
                first[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


def parse_yaml(text: str):
    """Parse YAML text like ``yaml.safe_load``, refusing duplicate keys."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, expected a YAML file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read ({e})") from None
    try:
        data = parse_yaml(text)
    except yaml.YAMLError as e:
        where = ""
        mark = getattr(e, "problem_mark", None)
        if mark is not None:
            where = f" line {mark.line + 1}, column {mark.column + 1}"
        problem = getattr(e, "problem", None) or str(e)
        if problem.startswith("duplicate key"):
            raise ConfigError(f"{path}:{where}: {problem}: give each key once per section") from None
        raise ConfigError(f"{path}:{where}: malformed YAML: {problem}") from None
    if data is None:
        log.warning("%s: the scenario file is empty: every field takes its default value", path)
        return {}
    if not isinstance(data, dict):
        raise ConfigError(
            f"{path}: top level is a {type(data).__name__}, expected a mapping of sections"
        )
    return data


def deep_merge(base: Mapping[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    """Recursively merge mappings; values of ``top`` win, lists are replaced whole."""
    out = copy.deepcopy(dict(base))
    for k, v in top.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def load_tree(path: str | Path, _stack: tuple[Path, ...] = ()) -> dict[str, Any]:
    """Read a YAML file and its includes into one plain dict (not validated)."""
    path = Path(path)
    key = path.resolve()
    if key in _stack:
        chain = " -> ".join(str(p) for p in (*_stack, key))
        raise ConfigError(f"{path}: include cycle: {chain}")
    data = _read_yaml(path)
    inc = data.pop("include", [])
    if isinstance(inc, str):
        inc = [inc]
    if not isinstance(inc, list) or not all(isinstance(i, str) for i in inc):
        raise ConfigError(f"{path}: include = {inc!r}: expected a path or a list of paths")
    merged: dict[str, Any] = {}
    for rel in inc:
        merged = deep_merge(merged, load_tree(path.parent / rel, (*_stack, key)))
    return deep_merge(merged, data)


# --------------------------------------------------------------------------- overrides


def _unwrap(annotation: Any) -> list[Any]:
    """The member types of Optional/Union annotations."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return [a for a in typing.get_args(annotation) if a is not type(None)]
    return [annotation]


def _models_of(annotation: Any) -> list[type[BaseModel]]:
    """The pydantic models an annotation can hold (members of unions, Annotated unwrapped)."""
    out = []
    for t in _unwrap(annotation):
        if typing.get_origin(t) is typing.Annotated:
            out += _models_of(typing.get_args(t)[0])
        elif isinstance(t, type) and issubclass(t, BaseModel):
            out.append(t)
        elif typing.get_origin(t) in (typing.Union, types.UnionType):
            out += _models_of(t)
    return out


def _check_path(dotted: str, model: type[BaseModel] | None = None) -> None:
    """Raise ConfigError unless ``dotted`` names a field of the schema.

    Through a union of sections (e.g. ``trajectory.motion``, discriminated by ``kind``) a
    path is accepted when any member has the field; validation then checks the chosen one.
    """
    parts = dotted.split(".")
    here: list[type[BaseModel]] = [model or Scenario]
    for i, part in enumerate(parts):
        if not here:
            return  # below a free-form value (dict): anything goes
        owners = [m for m in here if part in m.model_fields]
        if not owners:
            prefix = ".".join(parts[:i]) or "<root>"
            names = sorted({f for m in here for f in m.model_fields})
            raise ConfigError(
                f"--set {dotted}: unknown field {part!r} in {prefix}; expected one of {names}"
            )
        anns = [m.model_fields[part].annotation for m in owners]
        here = [t for a in anns for t in _models_of(a)]
        if not here and i < len(parts) - 1:
            if not any(typing.get_origin(a) in (dict, Mapping) for a in anns):
                raise ConfigError(
                    f"--set {dotted}: {'.'.join(parts[: i + 1])} is a value, not a section"
                )


def _defaults() -> dict[str, Any]:
    return Scenario().model_dump(mode="json")


def apply_overrides(tree: dict[str, Any], sets: Iterable[str]) -> dict[str, Any]:
    """Apply ``a.b.c=VALUE`` overrides (VALUE parsed as YAML) to a plain tree."""
    out = copy.deepcopy(tree)
    for item in sets:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected PATH=VALUE, e.g. camera.fov_deg=45")
        dotted, raw = item.split("=", 1)
        dotted = dotted.strip()
        if not dotted or any(not p for p in dotted.split(".")):
            raise ConfigError(f"--set {item!r}: empty field path")
        _check_path(dotted)
        try:
            value = parse_yaml(raw) if raw.strip() else None
        except yaml.constructor.ConstructorError as e:
            raise ConfigError(f"--set {item!r}: {e.problem}") from None
        except yaml.YAMLError:
            value = raw
        node = out
        default: Any = _defaults()
        parts = dotted.split(".")
        for p in parts[:-1]:
            default = default.get(p) if isinstance(default, dict) else None
            if not isinstance(node.get(p), dict):
                # A union section (discriminated by `kind`) keeps its default kind.
                node[p] = {"kind": default["kind"]} if isinstance(default, dict) and "kind" in default else {}
            node = node[p]
        node[parts[-1]] = value
    return out


# --------------------------------------------------------------------------- validation


def _clean_loc(tree: Any, loc: tuple) -> tuple[tuple, Any]:
    """Drop union tags (pydantic puts the discriminator value in the path); find the value."""
    out = []
    for k in loc:
        if isinstance(tree, Mapping) and isinstance(k, str) and k not in tree and tree.get("kind") == k:
            continue
        if isinstance(k, str) and k.startswith("function-"):
            continue
        out.append(k)
        try:
            tree = tree[k]
        except (KeyError, IndexError, TypeError):
            tree = None
    return tuple(out), tree


def _tag_of(m: type[BaseModel]) -> Any:
    f = m.model_fields.get("kind")
    return f.default if f is not None else None


def _allowed_fields(model: type[BaseModel], loc: tuple) -> list[str] | None:
    """Field names allowed at ``loc`` (raw pydantic loc, union tags included)."""
    here: list[type[BaseModel]] = [model]
    for k in loc:
        tagged = [m for m in here if len(here) > 1 and _tag_of(m) == k]
        if tagged:
            here = tagged
            continue
        owners = [m for m in here if k in m.model_fields]
        if not owners:
            return None
        here = [t for m in owners for t in _models_of(m.model_fields[k].annotation)]
    return sorted({f for m in here for f in m.model_fields}) or None


def format_validation_error(
    err: ValidationError, tree: Mapping[str, Any], source: str, model: type[BaseModel] = Scenario
) -> str:
    """One line per problem: ``source: field.path = value: what is allowed``."""
    lines = []
    for e in err.errors(include_url=False):
        loc, value = _clean_loc(tree, tuple(e["loc"]))
        path = ".".join(str(k) for k in loc) or "<root>"
        if e["type"] == "extra_forbidden":
            allowed = _allowed_fields(model, tuple(e["loc"])[:-1])
            hint = f"; expected one of {allowed}" if allowed else ""
            lines.append(f"{source}: unknown field {path!r}{hint}")
            continue
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] == "missing":
            lines.append(f"{source}: {path}: required field is missing")
        elif e["type"] == "value_error" and e.get("input") is not None and isinstance(e["input"], dict):
            lines.append(f"{source}: {path}: {msg}")
        elif e["type"] == "finite_number":
            lines.append(f"{source}: {path} = {value!r}: expected a finite number (not NaN or infinity)")
        else:
            lines.append(f"{source}: {path} = {value!r}: {msg}")
    return "\n".join(lines)


def validate(tree: Mapping[str, Any], *, source: str = "<config>") -> Scenario:
    """Validate a plain tree into a :class:`Scenario` (ConfigError on any problem)."""
    try:
        return Scenario.model_validate(tree)
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, tree, source)) from None


def load_scenario(path: str | Path | None, sets: Iterable[str] = ()) -> Scenario:
    """Load a YAML scenario (with includes), apply ``--set`` overrides, validate.

    ``path=None`` starts from the defaults.
    """
    tree = load_tree(path) if path is not None else {}
    tree = apply_overrides(tree, sets)
    return validate(tree, source=str(path) if path is not None else "<defaults>")


def dump_yaml(scenario: Scenario) -> str:
    """The fully resolved scenario (every default filled in) as YAML."""
    return yaml.safe_dump(scenario.model_dump(mode="json"), sort_keys=False)


def json_schema() -> dict[str, Any]:
    """JSON Schema of the scenario file, for editors."""
    return Scenario.model_json_schema()
