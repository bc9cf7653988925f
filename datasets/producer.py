"""The frame-producer interface: the one seam between dataset generation and the simulator.

The writer (:mod:`lunarsim.datasets.writer`) knows nothing about terrain, rendering or
sensors. It asks a *producer* how many frames a scenario has, for the sequence-level tables
once, and for each frame by index. The real producer (terrain patch -> render -> sensor ->
labels) and test producers implement the same small protocol and are chosen by name.

Contract
--------
A producer is an object with

``n_frames(scenario) -> int``
    Number of images in the sequence the scenario describes.
``prepare(scenario) -> context``
    Build heavy per-process state lazily (renderer, world, trajectory...). Called once per
    worker process and scenario; the context is cached and handed to every ``produce``
    call of that process. It must not influence the bytes of any frame (only speed).
``produce(context, scenario, index) -> FrameOutput``
    Frame ``index`` (0-based, in the full sequence). MUST be a pure function of
    ``(scenario, index)``: every random draw from ``lunarsim.rng.rng_for(scenario.seed,
    stage, index, ...)``, and any reuse of cached state (a terrain patch kept in the
    context) must give exactly what a fresh process would. The patch used for frame k
    must therefore be decided from k alone (e.g. from a patch schedule computed from the
    trajectory in ``prepare``), never from which frames this worker happened to do before.
``produce_static(scenario[, frames=(start, stop)]) -> dict[str, table]``
    Sequence-level tables, computed once in the parent process (a producer whose method
    takes ``frames`` gets the generated selection, part of the manifest: e.g. measurement
    tables spanning only the selected images): ``catalog``, ``imu``,
    ``star_tracker``, ``altimeter``, a high-rate ``trajectory`` truth... (any names but
    ``poses``, which the writer builds from the per-frame records). A table is a mapping
    column name -> 1-D (or (N, k), expanded) array; a
    :class:`~lunarsim.datasets.formats.SharedTable` (a table the producer hands to several
    datasets) is encoded once.

and optionally

``check(scenario)``
    Refuse (ConfigError / InputError) what would fail only once frames are being made
    (memory...). Called in the parent before ``n_frames`` and before anything is written;
    ``n_frames`` itself should refuse what the plan shows impossible (an underground camera).
``shared_state(scenario) -> object``
    Picklable state that is a pure function of the scenario (e.g. the frame plan), built
    once in the parent and handed to every worker's ``prepare(scenario, shared=state)``
    instead of being rebuilt by each of them (it must not influence any byte either).
``task_key(scenario, index) -> hashable``
    Frames with different keys are never put in one task (e.g. the terrain patch: a worker
    then builds a patch only for tasks that render it).
``frame_cost_s(scenario) -> float``
    Rough wall time of one frame on one core [s]; the default worker count weighs it
    against the start-up cost of a worker process.

and the attributes

``version: str``
    Recorded in the manifest; a resume refuses a dataset started by another version.
``uses_renderer: bool``
    When true each worker calls ``lunarsim.render.backend.init(threads=...)`` before the
    first ``prepare`` (drjit's thread pool is set before any kernel runs).
``chunk_frames: int``
    Consecutive frames per task (default: automatic). Larger chunks help a producer that
    reuses per-patch state across neighbouring frames; bytes never depend on it.

Producers are found by name: :func:`register_producer` maps a name to a factory (a
zero-argument callable returning the producer, or an import path ``"module:attr"``), and
any ``"module:attr"`` string works directly. Worker processes (spawned, or Dask workers)
receive only the import path, never the object, so a factory must live at module level.
"""

from __future__ import annotations

import importlib
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from lunarsim.errors import ConfigError

#: Name of the producer ``lunarsim generate`` uses unless ``--producer`` says otherwise.
DEFAULT_PRODUCER = "lunarsim"

#: Table name the writer reserves for the per-frame records (one row per image).
POSES_TABLE = "poses"

Table = Mapping[str, Any]


@dataclass
class FrameOutput:
    """Everything one frame contributes to a dataset.

    Attributes
    ----------
    image : (H, W) uint16
        The sensor image in DN (row 0 = top). Written as ``frames/<index>.png`` (or .tiff).
    layers : dict str -> (H, W) or (H, W, C) float32 (float16 / uint32 allowed)
        Float layers (``radiance`` [W m^-2 sr^-1], ``range`` [m], ``normal``...). Each is
        written as ``layers/<index>_<name>.exr``. The producer decides which to return,
        normally ``scenario.output.layers``.
    tables : dict str -> table
        Per-frame tables, mapping column -> (N,) array. ``labels`` (the crater label
        table, common column names) goes to ``labels/<index>.csv``; any other name ``t``
        to ``t/<index>.csv``.
    record : dict str -> scalar or short 1-D sequence
        One row of ``tables/poses.csv``: time [s], exposure [s], camera pose at shutter
        open/close, footprint, patch id and resolution... Sequences of k <= 4 values are
        expanded to ``name_x, name_y, name_z, name_w``. Units belong in the key names.
    seeds : dict str -> int
        Seeds this frame used (e.g. the Mitsuba seed); recorded in the manifest.
    """

    image: np.ndarray
    layers: dict[str, np.ndarray] = field(default_factory=dict)
    tables: dict[str, Table] = field(default_factory=dict)
    record: dict[str, Any] = field(default_factory=dict)
    seeds: dict[str, int] = field(default_factory=dict)


@runtime_checkable
class FrameProducer(Protocol):
    """What a frame producer implements (see the module documentation)."""

    def n_frames(self, scenario) -> int: ...

    def prepare(self, scenario) -> Any: ...

    def produce(self, context: Any, scenario, index: int) -> FrameOutput: ...

    def produce_static(self, scenario) -> dict[str, Table]: ...


Factory = Callable[[], FrameProducer]

#: name -> factory or "module:attr". The real pipeline registers itself here.
_REGISTRY: dict[str, Factory | str] = {
    DEFAULT_PRODUCER: "lunarsim.datasets.sequence:SequenceProducer",
}
_LOADED: dict[str, FrameProducer] = {}
_LOCK = threading.Lock()


def register_producer(name: str, factory: Factory | str) -> None:
    """Make a producer available under ``name`` (``--producer NAME``).

    Parameters
    ----------
    name : str
        Producer name (no ``:``).
    factory : callable or str
        Zero-argument callable returning a :class:`FrameProducer` (a class works), defined
        at module level so worker processes can import it; or an import path
        ``"module:attr"`` (imported only when used).
    """
    if not isinstance(name, str) or not name or ":" in name:
        raise ConfigError(f"producer name = {name!r}: expected a non-empty name without ':'")
    if not (callable(factory) or (isinstance(factory, str) and ":" in factory)):
        raise ConfigError(
            f"producer {name!r} factory = {factory!r}: expected a callable or 'module:attr'"
        )
    with _LOCK:
        _REGISTRY[name] = factory
        _LOADED.pop(name, None)


def registered_producers() -> list[str]:
    """Names registered with :func:`register_producer` (and the built-in default)."""
    return sorted(_REGISTRY)


def _import_attr(spec: str, name: str) -> Any:
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise ConfigError(f"producer = {name!r}: expected a registered name or 'module:attr'")
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as e:
        known = ", ".join(registered_producers())
        raise ConfigError(
            f"producer = {name!r}: cannot import module {module_name!r} ({e}); registered "
            f"producers: {known}; or give an importable 'module:attr'"
        ) from None
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise ConfigError(
                f"producer = {name!r}: module {module_name!r} has no attribute {attr!r}"
            ) from None
    return obj


def producer_spec(name: str) -> str:
    """The import path (``module:attr``) of a producer name, as sent to workers."""
    if ":" in name:
        return name
    try:
        entry = _REGISTRY[name]
    except KeyError:
        raise ConfigError(
            f"producer = {name!r}: expected one of {registered_producers()} or 'module:attr'"
        ) from None
    if isinstance(entry, str):
        return entry
    spec = f"{entry.__module__}:{entry.__qualname__}"
    if "<" in spec or entry.__module__ == "__main__":
        raise ConfigError(
            f"producer {name!r}: factory {spec} is not importable by worker processes; "
            "define it at module level in an importable module"
        )
    return spec


def load_producer(name: str) -> FrameProducer:
    """Instantiate (once per process) the producer a name or ``module:attr`` refers to."""
    spec = producer_spec(name)
    with _LOCK:
        if spec in _LOADED:
            return _LOADED[spec]
    factory = _import_attr(spec, name)
    if not callable(factory):
        raise ConfigError(f"producer = {name!r}: {spec} is not callable")
    producer = factory()
    missing = [m for m in ("n_frames", "prepare", "produce", "produce_static") if not callable(getattr(producer, m, None))]
    if missing:
        raise ConfigError(
            f"producer = {name!r}: {type(producer).__name__} lacks {missing}: a FrameProducer "
            "needs n_frames, prepare, produce and produce_static"
        )
    with _LOCK:
        _LOADED[spec] = producer
    return producer


def catalog_table(catalog) -> dict[str, np.ndarray]:
    """Columns of a :class:`lunarsim.terrain.CraterCatalog` for ``produce_static``'s
    ``catalog`` table, named and ordered as ``CraterCatalog.to_csv`` writes them, so that
    ``tables/catalog.csv`` reads back with ``CraterCatalog.from_csv`` (and
    :meth:`Dataset.crater_catalog`)."""
    c = np.asarray(catalog.center_pf, dtype=np.float64)
    return {
        "id": np.asarray(catalog.id, dtype=np.int64),
        "lat_rad": catalog.lat_rad,
        "lon_rad": catalog.lon_rad,
        "x_pf_m": c[:, 0],
        "y_pf_m": c[:, 1],
        "z_pf_m": c[:, 2],
        "diameter_m": catalog.diameter_m,
        "depth_m": catalog.depth_m,
        "rim_height_m": catalog.rim_height_m,
        "age_gyr": catalog.age_gyr,
        "degradation": catalog.degradation,
        "a_m": catalog.a_m,
        "b_m": catalog.b_m,
        "angle_rad": catalog.angle_rad,
        "crest_diameter_m": catalog.crest_diameter_m,
        "visible": np.asarray(catalog.visible, dtype=np.int64),
    }


def shared_state(producer: FrameProducer, scenario) -> Any:
    """The producer's ``shared_state(scenario)``, or None when it has none."""
    f = getattr(producer, "shared_state", None)
    return f(scenario) if callable(f) else None


def prepare_context(producer: FrameProducer, scenario, shared: Any = None) -> Any:
    """``producer.prepare(scenario)``, handing it the parent's shared state when there is one."""
    if shared is None:
        return producer.prepare(scenario)
    return producer.prepare(scenario, shared=shared)


def producer_version(producer: FrameProducer) -> str:
    """The producer's ``version`` attribute as a string ('' when it has none)."""
    return str(getattr(producer, "version", "") or "")
