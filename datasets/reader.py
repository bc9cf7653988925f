"""Reading datasets: ``lunarsim.datasets.open(path)`` -> a lazy, indexable :class:`Dataset`.

Nothing is loaded until asked for: ``ds[i]`` is a :class:`Frame` whose ``image``,
``labels`` and ``layers`` are read from disk on first access (and kept by that Frame
object only). Tables (``ds.table("imu")``) are read once per Dataset and cached.

>>> ds = lunarsim.datasets.open("out/demo")          # doctest: +SKIP
>>> len(ds), ds.scenario.camera.width_px
>>> f = ds[0]; f.image.shape, f.labels["u_px"], f.record["t_s"]
>>> ds.table("imu")["t_s"]; ds.catalog["diameter_m"]
>>> for image, target in ds.torch_style(): ...      # no torch import needed

The files are plain PNG/TIFF, OpenEXR and CSV, so other tools read them as well.

A damaged file is an :class:`~lunarsim.errors.InputError` naming it (never a Pillow, OpenEXR
or csv error). ``open(path, check=True)`` trusts nothing: the manifest is checked against
itself first (:func:`lunarsim.datasets.verify.manifest_problems`) and every file read is
compared with the size and SHA-256 the manifest lists (off by default: hashing costs about as
much as decoding; ``lunarsim verify`` checks every file at once).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator, Mapping, Sequence
from functools import cached_property
from pathlib import Path
from typing import Any, overload

import numpy as np

from lunarsim.errors import InputError, LunarsimError

from . import formats
from . import manifest as mf
from .producer import POSES_TABLE


class Table(dict):
    """A table: a dict column name -> (N,) numpy array, plus row helpers."""

    @property
    def n_rows(self) -> int:
        """Number of rows (0 for a table without columns)."""
        return len(next(iter(self.values()))) if self else 0

    @property
    def columns(self) -> list[str]:
        return list(self)

    def row(self, i: int) -> dict[str, Any]:
        """Row ``i`` as a dict of Python scalars."""
        return {k: v[i].item() for k, v in self.items()}

    def select(self, mask) -> Table:
        """Rows where ``mask`` (bool array or index array) selects."""
        return Table({k: v[mask] for k, v in self.items()})

    def __repr__(self) -> str:
        return f"Table({self.n_rows} rows: {', '.join(self)})"


def _empty_table(columns: Mapping[str, str]) -> Table:
    out = Table()
    for name, dtype in columns.items():
        out[name] = np.array([], dtype=str if dtype == "str" else np.dtype(dtype))
    return out


def read_table(path: str | Path, columns: Mapping[str, str] | None = None) -> Table:
    """Read a CSV table (typed by ``columns`` name -> type, else inferred)."""
    path = Path(path)
    return Table(formats.decode_csv(formats.read_file(path, "table file"), schema=columns, source=str(path)))


class Layers(Mapping):
    """Lazy mapping layer name -> (H, W) or (H, W, C) array, read from EXR on access."""

    def __init__(self, files: Mapping[str, str], load):
        self._files = dict(files)  # layer name -> path relative to the dataset
        self._load = load
        self._cache: dict[str, np.ndarray] = {}

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._files:
            raise KeyError(f"layer {name!r}: this frame has {sorted(self._files)}")
        if name not in self._cache:
            self._cache[name] = self._load(self._files[name])
        return self._cache[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._files)

    def __len__(self) -> int:
        return len(self._files)

    def __repr__(self) -> str:
        return f"Layers({sorted(self._files)})"


class Frame:
    """One frame of a dataset; file contents are read lazily.

    Attributes
    ----------
    index : int
        Index in the sequence (file names use it).
    position : int
        Position in the dataset (``ds[position]``).
    record : dict
        The frame's row of ``tables/poses.csv`` (time, pose, exposure, footprint...).
    files : dict relative path -> Path
    """

    def __init__(self, dataset: Dataset, position: int, entry: Mapping[str, Any]):
        self.dataset = dataset
        self.position = position
        self.index: int = entry["index"]
        self.seeds: dict[str, int] = dict(entry.get("seeds", {}))
        self.files: dict[str, Path] = {rel: dataset.path / rel for rel in entry.get("files", {})}

    def _by_prefix(self, prefix: str, suffix: str) -> dict[str, Path]:
        return {rel: p for rel, p in self.files.items() if rel.startswith(prefix) and rel.endswith(suffix)}

    @cached_property
    def image(self) -> np.ndarray:
        """(H, W) uint16 sensor image [DN]."""
        imgs = self._by_prefix("frames/", "")
        if not imgs:
            raise InputError(f"{self.dataset.path}: frame {self.index} has no image file")
        rel = next(iter(imgs))
        return formats.decode_image(self.dataset.read_bytes(rel), source=str(imgs[rel]))

    @cached_property
    def record(self) -> dict[str, Any]:
        """This frame's row of the poses table."""
        return self.dataset._record(self.index)

    @property
    def pose(self) -> dict[str, Any]:
        """Alias of :attr:`record`."""
        return self.record

    @cached_property
    def layers(self) -> Layers:
        """Lazy float layers (``frame.layers["range"]``)."""
        pre = f"layers/{self.index:06d}_"
        ds = self.dataset
        return Layers({rel[len(pre):-4]: rel for rel in self._by_prefix(pre, ".exr")},
                      lambda rel: formats.decode_exr(ds.read_bytes(rel), source=str(ds.path / rel)))

    def table(self, name: str) -> Table:
        """A per-frame table (empty, with its columns, if this frame has none)."""
        rel = f"{name}/{self.index:06d}.csv"
        meta = self.dataset.manifest.get("tables", {}).get(name)
        if meta is None or "per_frame" not in meta:
            raise KeyError(f"per-frame table {name!r}: dataset has {self.dataset.frame_tables}")
        if rel not in self.files:
            return _empty_table(meta["columns"])
        return self.dataset.read_table(rel, meta["columns"])

    @cached_property
    def labels(self) -> Table:
        """Crater labels of this frame (columns as in the shared label contract)."""
        if "labels" not in self.dataset.frame_tables:
            return Table()
        return self.table("labels")

    def __repr__(self) -> str:
        return f"Frame(index={self.index}, files={len(self.files)})"


class Dataset(Sequence):
    """A dataset directory opened for reading (see :func:`open_dataset`)."""

    def __init__(self, path: str | Path, manifest: Mapping[str, Any], *, check: bool = False):
        self.path = Path(path)
        self.manifest: dict[str, Any] = dict(manifest)
        self.check = bool(check)
        """Compare every file read with the manifest's size and SHA-256."""
        self._listed = mf.listed_files(self.manifest)
        self._entries = [e for e in self.manifest.get("frames", []) if e.get("status") == "done"]
        self._tables: dict[str, Table] = {}
        self._rows: dict[int, int] | None = None

    # -- sequence protocol
    def __len__(self) -> int:
        return len(self._entries)

    @overload
    def __getitem__(self, i: int) -> Frame: ...
    @overload
    def __getitem__(self, i: slice) -> list[Frame]: ...

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if isinstance(i, bool) or not isinstance(i, int | np.integer):
            raise TypeError(f"dataset index {i!r}: expected an int or a slice")
        n = len(self)
        j = int(i) + n if i < 0 else int(i)
        if not 0 <= j < n:
            raise IndexError(f"frame position {i}: dataset has {n} frames")
        return Frame(self, j, self._entries[j])

    @property
    def indices(self) -> list[int]:
        """Sequence indices of the frames, in dataset order."""
        return [e["index"] for e in self._entries]

    def frame(self, index: int) -> Frame:
        """The frame with sequence index ``index`` (``ds[k]`` is by position)."""
        for j, e in enumerate(self._entries):
            if e["index"] == index:
                return Frame(self, j, e)
        raise KeyError(f"frame index {index}: dataset holds {self.indices[:1]}..{self.indices[-1:]}")

    # -- files
    def read_bytes(self, rel: str) -> bytes:
        """The bytes of the dataset file ``rel`` (checked against the manifest with ``check``)."""
        p = self.path / rel
        data = formats.read_file(p, "dataset file")
        if self.check:
            info = self._listed.get(rel)
            if info is None:
                raise InputError(f"{p}: not listed in {self.path / mf.MANIFEST_NAME}")
            digest = hashlib.sha256(data).hexdigest()
            if len(data) != info.get("bytes") or digest != info.get("sha256"):
                raise InputError(
                    f"{p}: corrupt: {len(data)} bytes with SHA-256 {digest[:16]}..., the manifest "
                    f"lists {info.get('bytes')} bytes with {str(info.get('sha256'))[:16]}...; run "
                    f"lunarsim verify {self.path}"
                )
        return data

    def read_table(self, rel: str, columns: Mapping[str, str] | None = None) -> Table:
        """A CSV table of the dataset (typed by ``columns``)."""
        return Table(formats.decode_csv(self.read_bytes(rel), schema=columns, source=str(self.path / rel)))

    # -- metadata
    @cached_property
    def scenario(self):
        """The resolved scenario the dataset was made from (validated)."""
        from lunarsim.config import validate

        return validate(self.manifest["scenario"], source=str(self.path / mf.MANIFEST_NAME))

    @property
    def complete(self) -> bool:
        return self.manifest.get("status") == "complete"

    @property
    def table_names(self) -> list[str]:
        """Names of the sequence-level tables (``poses``, ``catalog``, ``imu``...)."""
        return sorted(k for k, v in self.manifest.get("tables", {}).items() if "file" in v)

    @property
    def frame_tables(self) -> list[str]:
        """Names of the per-frame tables (``labels``...)."""
        return sorted(k for k, v in self.manifest.get("tables", {}).items() if "per_frame" in v)

    def table(self, name: str) -> Table:
        """A sequence-level table, read once and cached."""
        if name not in self._tables:
            meta = self.manifest.get("tables", {}).get(name)
            if meta is None or "file" not in meta:
                raise KeyError(f"table {name!r}: dataset {self.path} has {self.table_names}")
            self._tables[name] = self.read_table(meta["file"], meta.get("columns"))
        return self._tables[name]

    @property
    def poses(self) -> Table:
        """One row per frame: ``frame`` index and the producer's record."""
        return self.table(POSES_TABLE)

    @property
    def catalog(self) -> Table:
        """The crater catalog table (the georeferenced database nav matches against)."""
        return self.table("catalog")

    def crater_catalog(self):
        """The catalog as a :class:`lunarsim.terrain.CraterCatalog` (when the producer wrote
        it with :func:`~lunarsim.datasets.producer.catalog_table`)."""
        from lunarsim.terrain import CraterCatalog

        meta = self.manifest.get("tables", {}).get("catalog")
        if meta is None or "file" not in meta:
            raise KeyError(f"table 'catalog': dataset {self.path} has {self.table_names}")
        self.read_table(meta["file"], meta.get("columns"))  # damage is reported as for any table
        try:
            return CraterCatalog.from_csv(self.path / meta["file"])
        except LunarsimError:
            raise
        except Exception as e:
            raise InputError(f"{self.path / meta['file']}: not a crater catalog ({type(e).__name__}: {e})") from None

    def _record(self, index: int) -> dict[str, Any]:
        if POSES_TABLE not in self.manifest.get("tables", {}):
            return {}
        poses = self.poses
        if self._rows is None:
            self._rows = {int(k): r for r, k in enumerate(poses["frame"])}
        return poses.row(self._rows[index])

    def torch_style(self, **kwargs) -> FrameDataset:
        """A PyTorch-style ``(image, target)`` view (see :class:`FrameDataset`)."""
        return FrameDataset(self, **kwargs)

    def __repr__(self) -> str:
        return f"Dataset({str(self.path)!r}, {len(self)} frames, {self.manifest.get('status')})"


class FrameDataset:
    """PyTorch-style adapter (``__len__``/``__getitem__``) that needs no torch import.

    ``ds_t[i]`` returns ``(image, target)``: ``image`` (H, W) float32 (DN times ``scale``),
    ``target`` a dict with ``index`` (int), ``labels`` (dict column -> array), ``record``
    (dict) and ``layers`` (dict name -> array for the requested ``layers``). ``transform``
    (optional) is applied to ``(image, target)`` and its result returned. Wrap it in a
    ``torch.utils.data.DataLoader`` directly.
    """

    def __init__(self, dataset: Dataset, *, layers: Sequence[str] = (), scale: float = 1.0,
                 transform=None):
        self.dataset = dataset
        self.layers = tuple(layers)
        self.scale = float(scale)
        self.transform = transform

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int):
        f = self.dataset[i]
        image = f.image.astype(np.float32)
        if self.scale != 1.0:
            image *= np.float32(self.scale)
        target = {
            "index": f.index,
            "labels": dict(f.labels),
            "record": f.record,
            "layers": {name: f.layers[name] for name in self.layers},
        }
        if self.transform is not None:
            return self.transform(image, target)
        return image, target


def open_dataset(path: str | Path, *, allow_incomplete: bool = False, check: bool = False) -> Dataset:
    """Open a dataset directory lazily (``lunarsim.datasets.open``).

    Parameters
    ----------
    path : path-like
        Directory written by ``lunarsim generate``.
    allow_incomplete : bool
        Open an unfinished dataset (only the frames done when its manifest was last
        written are visible); by default that is an error.
    check : bool
        Integrity check: refuse a manifest that contradicts itself (edited scenario, frame
        list, selection or counts) and compare every file read with the size and SHA-256 the
        manifest lists. Off by default (hashing costs time); ``lunarsim verify`` does it for
        every file.

    Raises
    ------
    InputError
        Not a dataset, or unfinished (unless ``allow_incomplete``); with ``check``, an
        inconsistent manifest. Reading a damaged file later raises InputError naming it.
    """
    path = Path(path)
    m = mf.read(path)
    if check:
        from .verify import manifest_problems

        problems = manifest_problems(m)
        if problems:
            more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
            raise InputError(f"{path / mf.MANIFEST_NAME}: inconsistent: {problems[0]}{more}; run "
                             f"lunarsim verify {path}")
    if m.get("status") != "complete" and not allow_incomplete:
        raise InputError(
            f"{path}: dataset is incomplete ({m.get('n_done', 0)} of {m.get('n_frames')} frames "
            "recorded); finish it with lunarsim generate --resume, or pass allow_incomplete=True"
        )
    return Dataset(path, m, check=check)
