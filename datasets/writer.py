"""Dataset writer: resumable, deterministic generation of a dataset directory.

Layout (see ../shared/DESIGN.md and :mod:`lunarsim.datasets.manifest`)::

    DIR/manifest.json               canonical JSON, the root of trust (hashes of all files)
    DIR/frames/000000.png           16-bit image (or .tiff)
    DIR/layers/000000_range.exr     float layers, one file per layer
    DIR/labels/000000.csv           per-frame crater labels (other per-frame tables: T/000000.csv)
    DIR/tables/poses.csv            one row per frame: index + the producer's record
    DIR/tables/catalog.csv ...      sequence-level tables (catalog, imu, star_tracker...)

While a dataset is being written it also holds ``DIR/.lunarsim/``: a lock and one *done
marker* per finished frame (``done/000000.json``: its files with SHA-256 and size, record,
seeds). A frame is done exactly when its marker exists; the marker is written (atomically)
only after every file of the frame is in place. Every file goes through
:func:`lunarsim.datasets.atomic.write_bytes`, so a kill at any instant leaves complete files
plus, at worst, temporary files that the next run deletes. When the last frame is done the
``poses`` table and the final manifest are written from the markers (in index order, so no
byte depends on the worker count or the completion order) and ``.lunarsim/`` is removed.

Frames are pure functions of (scenario, index), so ``resume`` simply produces the frames
without a marker again and ends with the bytes of an uninterrupted run.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lunarsim.errors import ConfigError, InputError, LunarsimError, OutputError

from . import formats
from . import manifest as mf
from .atomic import (
    DirLock,
    FencedOut,
    WriteFence,
    fsync_dir,
    make_dirs,
    output_error,
    remove_temp_files,
    write_bytes,
)
from .producer import (
    DEFAULT_PRODUCER,
    POSES_TABLE,
    FrameOutput,
    load_producer,
    producer_spec,
    producer_version,
)

log = logging.getLogger(__name__)

WORK_DIR = ".lunarsim"
DONE_DIR = f"{WORK_DIR}/done"
STATIC_MARKER = "static.json"
LABELS_TABLE = "labels"
#: Top-level names a per-frame table may not take.
RESERVED = frozenset({"frames", "layers", "tables", "manifest.json", WORK_DIR, "lunarsim"})
_SUFFIXES = ("x", "y", "z", "w")


class GenerationError(LunarsimError, RuntimeError):
    """A frame could not be produced (producer failure, dead worker, lost cluster)."""


@dataclass(frozen=True)
class GenerateResult:
    """What :func:`generate` did."""

    path: Path
    n_frames: int
    """Frames in the dataset."""
    produced: int
    """Frames produced by this call."""
    reused: int
    """Frames already done by an earlier, interrupted run (resume)."""
    complete: bool


# --------------------------------------------------------------------------- file names


def image_name(index: int, fmt: str) -> str:
    return f"frames/{index:06d}.{'tiff' if fmt == 'tiff' else 'png'}"


def layer_name(index: int, layer: str) -> str:
    return f"layers/{index:06d}_{layer}.exr"


def frame_table_name(index: int, table: str) -> str:
    return f"{table}/{index:06d}.csv"


def table_name(table: str) -> str:
    return f"tables/{table}.csv"


def marker_name(index: int) -> str:
    return f"{DONE_DIR}/{index:06d}.json"


# --------------------------------------------------------------------------- records


def canonical_record(record: Mapping[str, Any], where: str) -> dict[str, Any]:
    """Flatten a frame record to JSON scalars (int, float, bool, str, None), expanding vectors."""
    out: dict[str, Any] = {}
    for key, value in record.items():
        formats.check_name(f"{where} record key", key)
        if value is None or isinstance(value, str):  # None: no value (empty cell / NaN)
            items = {key: value}
        else:
            arr = np.asarray(value)
            if arr.ndim == 0:
                items = {key: arr.item()}
            elif arr.ndim == 1:
                sfx = _SUFFIXES[: len(arr)] if len(arr) <= 4 else [str(j) for j in range(len(arr))]
                items = {f"{key}_{s}": v for s, v in zip(sfx, arr.tolist(), strict=True)}
            else:
                raise InputError(
                    f"{where} record {key!r}: shape {arr.shape}: expected a scalar or a 1-D sequence"
                )
        for k, v in items.items():
            if v is not None and not isinstance(v, bool | int | float | str):
                raise InputError(f"{where} record {k!r} = {v!r}: expected a number, bool or string")
            if k in out:
                raise InputError(f"{where} record: key {k!r} appears twice")
            out[k] = v
    return out


def records_table(records: list[tuple[int, dict[str, Any]]]) -> dict[str, np.ndarray]:
    """The ``poses`` table: column ``frame`` plus every record key (first-seen order)."""
    keys: dict[str, None] = {}
    for _, r in records:
        keys.update(dict.fromkeys(r))
    cols: dict[str, np.ndarray] = {"frame": np.array([i for i, _ in records], dtype=np.int64)}
    for k in keys:
        vals = [r.get(k) for _, r in records]
        present = [v for v in vals if v is not None]
        if present and all(isinstance(v, str) for v in present):
            cols[k] = np.array(["" if v is None else v for v in vals], dtype=str)
        elif len(present) == len(vals) and all(isinstance(v, bool) for v in vals):
            cols[k] = np.array(vals, dtype=bool)
        elif len(present) == len(vals) and all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
            cols[k] = np.array(vals, dtype=np.int64)
        elif all(isinstance(v, int | float) for v in present):
            cols[k] = np.array([np.nan if v is None else float(v) for v in vals], dtype=np.float64)
        else:
            raise InputError(f"record {k!r}: mixes strings and numbers across frames")
    return cols


# --------------------------------------------------------------------------- one frame


def _check_output(out: Any, index: int) -> FrameOutput:
    if not isinstance(out, FrameOutput):
        raise InputError(f"frame {index}: producer returned {type(out).__name__}: expected FrameOutput")
    return out


def encode_frame(out: FrameOutput, index: int, output_cfg) -> tuple[dict[str, bytes], dict[str, Any]]:
    """Encode one frame's files.

    Returns
    -------
    files : dict relative path -> bytes, in a fixed order
    tables : dict table name -> {"file", "columns"} for the manifest
    """
    where = f"frame {index}"
    files: dict[str, bytes] = {}
    try:
        files[image_name(index, output_cfg.image_format)] = formats.encode_image(
            out.image, output_cfg.image_format, level=output_cfg.png_compression_level
        )
    except InputError as e:
        raise InputError(f"{where}: {e}") from None
    for layer in sorted(out.layers):
        formats.check_name(f"{where} layer name", layer)
        files[layer_name(index, layer)] = formats.encode_exr(
            out.layers[layer], compression=output_cfg.exr_compression, name=f"{where} {layer}"
        )
    tables: dict[str, Any] = {}
    for tname in sorted(out.tables):
        if tname in RESERVED or tname == POSES_TABLE:
            raise InputError(f"{where}: per-frame table name {tname!r} is reserved; choose another")
        cols = formats.normalize_table(tname, out.tables[tname])
        rel = frame_table_name(index, tname)
        files[rel] = formats.encode_csv(cols)
        tables[tname] = {"file": rel, "columns": formats.table_schema(cols)}
    return files, tables


def _file_info(data: bytes) -> dict[str, Any]:
    import hashlib

    return {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


def write_files(root: Path, files: Mapping[str, bytes], *, fsync: bool,
                fence: WriteFence | None = None) -> dict[str, Any]:
    """Write several files atomically (each rename fenced by ``fence``); on any failure
    remove the ones this call wrote."""
    written: list[Path] = []
    info: dict[str, Any] = {}
    try:
        for rel, data in files.items():
            path = root / rel
            make_dirs(path.parent)
            write_bytes(path, data, fsync=fsync, sync_dir=False, fence=fence)
            written.append(path)
            info[rel] = _file_info(data)
        if fsync:
            for d in sorted({p.parent for p in written}):
                fsync_dir(d)
    except FencedOut:
        raise  # the dataset is another run's now: touch nothing
    except BaseException:
        for p in written:
            with contextlib.suppress(OSError):
                p.unlink()
        raise
    return info


def write_frame(root: Path, index: int, out: FrameOutput, output_cfg, *, fsync: bool = True,
                fence: WriteFence | None = None) -> dict[str, Any]:
    """Write all files of frame ``index``, then its done marker; return the marker content.

    With ``fence`` (the dataset holder's identity), nothing is renamed into the dataset
    once that holder is gone or replaced (:class:`~lunarsim.datasets.atomic.FencedOut`)."""
    out = _check_output(out, index)
    record = canonical_record(out.record, f"frame {index}")
    seeds = {str(k): int(v) for k, v in sorted(out.seeds.items())}
    files, tables = encode_frame(out, index, output_cfg)
    info = write_files(root, files, fsync=fsync, fence=fence)
    entry = {"index": index, "files": info, "record": record, "seeds": seeds, "tables": tables}
    try:
        write_bytes(root / marker_name(index), json.dumps(entry).encode(), fsync=fsync, fence=fence)
    except FencedOut:
        raise  # the dataset is another run's now: touch nothing
    except BaseException:  # no marker: the frame's files must not stay behind either
        for rel in info:
            with contextlib.suppress(OSError):
                (root / rel).unlink()
        raise
    return entry


# --------------------------------------------------------------------------- static tables


def write_static(root: Path, tables: Mapping[str, Any], *, fsync: bool = True) -> dict[str, Any]:
    """Write the sequence-level tables and their marker; return the marker content."""
    if not isinstance(tables, Mapping):
        raise InputError(f"produce_static returned {type(tables).__name__}: expected a dict of tables")
    files: dict[str, bytes] = {}
    schemas: dict[str, Any] = {}
    for name in sorted(tables):
        if name == POSES_TABLE:
            raise InputError(
                f"static table name {name!r} is reserved for the per-frame records; "
                "call it e.g. 'trajectory'"
            )
        table = tables[name]
        if isinstance(table, formats.SharedTable):  # encoded once for every dataset sharing it
            schema, files[table_name(name)] = table.encoded(name)
        else:
            cols = formats.normalize_table(name, table)
            files[table_name(name)] = formats.encode_csv(cols)
            schema = formats.table_schema(cols)
        schemas[name] = {"file": table_name(name), "columns": schema}
    info = write_files(root, files, fsync=fsync)
    marker = {"files": info, "tables": schemas}
    write_bytes(root / DONE_DIR / STATIC_MARKER, json.dumps(marker).encode(), fsync=fsync)
    return marker


# --------------------------------------------------------------------------- markers


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except (OSError, ValueError, UnicodeDecodeError) as e:
        log.warning("ignoring unreadable marker %s (%s)", path, e)
        return None


def _files_present(root: Path, files: Mapping[str, Any]) -> bool:
    for rel, info in files.items():
        try:
            if (root / rel).stat().st_size != info["bytes"]:
                return False
        except OSError:
            return False
    return True


def read_markers(root: Path, indices: Iterable[int]) -> dict[int, dict[str, Any]]:
    """Done markers of ``indices`` whose files are all present (others are redone)."""
    done: dict[int, dict[str, Any]] = {}
    for i in indices:
        entry = _read_json(root / marker_name(i))
        if entry is None:
            continue
        if entry.get("index") == i and _files_present(root, entry.get("files", {})):
            done[i] = entry
        else:
            log.warning("frame %d: files missing or changed since it was done; redoing it", i)
            with contextlib.suppress(OSError):
                (root / marker_name(i)).unlink()
    return done


def read_static_marker(root: Path) -> dict[str, Any] | None:
    m = _read_json(root / DONE_DIR / STATIC_MARKER)
    if m is not None and _files_present(root, m.get("files", {})):
        return m
    return None


# --------------------------------------------------------------------------- manifest


def assemble_manifest(
    head: Mapping[str, Any],
    indices: list[int],
    done: Mapping[int, dict[str, Any]],
    static: Mapping[str, Any] | None,
    poses_info: Mapping[str, Any] | None = None,
    poses_columns: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """The manifest for the frames done so far (complete when every frame is done)."""
    complete = all(i in done for i in indices) and static is not None and poses_info is not None
    tables: dict[str, Any] = {}
    files: dict[str, Any] = {}
    if static is not None:
        tables.update(static["tables"])
        files.update(static["files"])
    for i in indices:  # per-frame table schemas: from the lowest index that has the table
        for tname, t in done.get(i, {}).get("tables", {}).items():
            tables.setdefault(tname, {"per_frame": f"{tname}/{{index:06d}}.csv", "columns": t["columns"]})
    if poses_info is not None:
        files.update(poses_info)
        tables[POSES_TABLE] = {"file": table_name(POSES_TABLE), "columns": dict(poses_columns or {})}
    frames = []
    for i in indices:
        e = done.get(i)
        if e is None:
            frames.append({"index": i, "status": "pending"})
        else:
            frames.append({"index": i, "status": "done", "files": e["files"], "seeds": e["seeds"]})
    m = dict(head)
    m.update(
        status="complete" if complete else "incomplete",
        n_done=sum(1 for i in indices if i in done),
        tables=tables,
        files=files,
        frames=frames,
    )
    return m


def finalize(root: Path, head: Mapping[str, Any], indices: list[int], done: Mapping[int, dict[str, Any]],
             static: Mapping[str, Any], *, fsync: bool, fence: WriteFence | None = None) -> dict[str, Any]:
    """Write ``tables/poses.csv`` and complete the dataset in one atomic step.

    The manifest listing every file is first written with status ``incomplete`` (a dataset
    that ``--resume`` finishes from the manifest alone), the work folder is removed, and only
    then does the rename of the manifest with status ``complete`` make the dataset complete:
    a kill at any point leaves either a resumable dataset or a complete one with nothing extra.
    """
    poses = records_table([(i, done[i]["record"]) for i in indices])
    info = write_files(root, {table_name(POSES_TABLE): formats.encode_csv(poses)}, fsync=fsync)
    m = assemble_manifest(head, indices, done, static, info, formats.table_schema(poses))
    mf.write(root, {**m, "status": "incomplete"}, fsync=fsync)
    _commit(root, m, fence=fence, fsync=fsync)
    return m


def _commit(root: Path, m: Mapping[str, Any], *, fence: WriteFence | None, fsync: bool) -> None:
    """Remove the work folder, then write the complete manifest (the commit point)."""
    if fence is not None:
        fence.retire()  # no helper may rename anything from here on
    _remove_work_dir(root)
    remove_temp_files(root)
    mf.write(root, m, fsync=fsync)


def completion_interrupted(root: Path, m: Mapping[str, Any]) -> bool:
    """Whether ``m`` is the staged manifest of :func:`finalize` (every frame done, the poses
    table listed, status still ``incomplete``) with all its files in place."""
    frames = m.get("frames", [])
    return (
        m.get("status") == "incomplete"
        and table_name(POSES_TABLE) in m.get("files", {})
        and len(frames) == m.get("n_frames")
        and all(e.get("status") == "done" for e in frames)
        and _files_present(root, mf.listed_files(m))
    )


# --------------------------------------------------------------------------- checks


def parse_frames(text: str | None) -> tuple[int | None, int | None]:
    """Parse ``--frames``: ``a:b``, ``a:``, ``:b`` or ``k`` (one frame)."""
    if text is None:
        return None, None
    t = text.strip()
    try:
        if ":" in t:
            a, b = t.split(":", 1)
            return (int(a) if a.strip() else None, int(b) if b.strip() else None)
        k = int(t)
        return k, k + 1
    except ValueError:
        raise ConfigError(f"--frames = {text!r}: expected START:STOP, START:, :STOP or one index") from None


def resolve_selection(frames: tuple[int | None, int | None] | slice | None, n: int) -> tuple[int, int]:
    """Resolve a (start, stop) selection of an ``n``-frame sequence to ``0 <= start < stop <= n``.

    Negative values count from the end (Python slices); a bound beyond the sequence is refused
    rather than clipped, so ``--frames 6:100`` of 8 frames never quietly makes 2 frames.
    """
    if frames is None:
        return 0, n
    if isinstance(frames, slice):
        if frames.step not in (None, 1):
            raise ConfigError(f"frames = {frames!r}: expected a contiguous range (step 1)")
        frames = (frames.start, frames.stop)
    shown = f"--frames = {'' if frames[0] is None else frames[0]}:{'' if frames[1] is None else frames[1]}"
    start, stop, _ = slice(*frames).indices(n)
    if stop <= start:
        raise ConfigError(
            f"{shown}: selects no frame of the {n}-frame sequence (valid indices 0..{n - 1})"
        )
    for name, v in zip(("start", "stop"), frames, strict=True):
        if v is not None and not -n <= v <= n:
            raise ConfigError(
                f"{shown}: {name} {v} is outside the {n}-frame sequence (valid indices 0..{n - 1}); "
                f"expected {start}:{stop} for the frames it overlaps, or {start}: for all from {start} on"
            )
    return start, stop


def _n_frames(producer, scenario, name: str) -> int:
    n = producer.n_frames(scenario)
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ConfigError(f"producer {name!r}: n_frames = {n!r}: expected an integer >= 1")
    return int(n)


def _dir_state(root: Path) -> str:
    """'absent', 'empty', 'dataset' or 'foreign'."""
    if not root.exists():
        return "absent"
    if not root.is_dir():
        raise OutputError(f"-o {root}: is a file, expected a directory for the dataset")
    if (root / mf.MANIFEST_NAME).exists():
        return "dataset"
    try:
        names = [n for n in os.listdir(root) if n != WORK_DIR]
    except OSError as e:
        raise output_error(root, e, "list") from None
    return "empty" if not names else "foreign"


def check_resumable(m: Mapping[str, Any], head: Mapping[str, Any], root: Path) -> None:
    """Refuse to resume a dataset started from another scenario / producer / environment
    (and, when ``head`` has a ``selection``, another frame selection)."""
    problems = []
    if m.get("scenario_sha256") != head["scenario_sha256"]:
        diff = mf.tree_diff(m.get("scenario"), head["scenario"])
        shown = "; ".join(diff[:5]) + (f"; ... ({len(diff)} differences)" if len(diff) > 5 else "")
        problems.append(f"a different scenario ({shown or 'unreadable scenario'})")
    if m.get("producer") != head["producer"]:
        problems.append(f"producer {m.get('producer')} (now {head['producer']})")
    if "selection" in head and m.get("selection") != head["selection"]:
        s = m.get("selection", {})
        problems.append(
            f"frames {s.get('start')}:{s.get('stop')} of {s.get('sequence_frames')} "
            f"(now {head['selection']['start']}:{head['selection']['stop']} of "
            f"{head['selection']['sequence_frames']})"
        )
    if m.get("versions") != head["versions"]:
        old, new = m.get("versions", {}), head["versions"]
        changed = [f"{k} {old.get(k)} -> {new.get(k)}" for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
        problems.append(f"other package versions ({', '.join(changed)}); resumed frames could differ in bytes")
    if problems:
        raise OutputError(
            f"{root}: cannot resume: the dataset was started with " + "; and ".join(problems)
            + ". Use the same scenario, --set overrides, --frames and environment, or --force to start over"
        )


def _clear_dataset(root: Path) -> None:
    """Remove a lunarsim dataset's content (``--force``), keeping the directory itself (and
    with it the :class:`DirLock` the caller holds)."""
    for entry in os.listdir(root):
        p = root / entry
        try:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
        except OSError as e:
            raise output_error(p, e, "remove") from None


def available_cores() -> int:
    """CPU cores this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


# --------------------------------------------------------------------------- generate


def generate(
    scenario,
    out_dir: str | os.PathLike,
    *,
    producer: str | None = None,
    frames: tuple[int | None, int | None] | slice | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    threads: int | None = None,
    resume: bool = False,
    force: bool = False,
    progress: bool | None = None,
    fsync: bool = True,
) -> GenerateResult:
    """Generate (or finish) the dataset of a scenario in ``out_dir``.

    Parameters
    ----------
    scenario : lunarsim.config.Scenario
        Validated scenario; decides every byte (with the producer and package versions).
    out_dir : path-like
        Dataset directory: created if absent; an empty directory is used as is.
    producer : str, optional
        Registered producer name or ``"module:attr"`` (default
        :data:`~lunarsim.datasets.producer.DEFAULT_PRODUCER`; on resume: the dataset's).
    frames : (start, stop) or slice, optional
        Generate only frames [start, stop) of the sequence (file names keep the sequence
        index). On resume the dataset's own selection is the default.
    workers : int, optional
        Parallel workers (default: chosen from the job size and the producer's frame cost,
        :func:`~lunarsim.datasets.parallel.choose_workers`). 1 runs in this process.
    scheduler : str, optional
        ``None``: a local process pool (spawn); ``"local"``: a Dask LocalCluster of
        ``workers`` processes; ``"tcp://host:port"``: an existing Dask cluster (its
        workers must see ``out_dir`` on a shared file system).
    threads : int, optional
        drjit threads per worker (default: cores / workers).
    resume : bool
        Finish an interrupted dataset; refuses one started from another scenario.
    force : bool
        Delete an existing dataset in ``out_dir`` and start over.
    progress : bool, optional
        tqdm progress bar on stderr (default: when stderr is a terminal).
    fsync : bool
        Flush each file to disk before renaming it into place.

    Returns
    -------
    GenerateResult

    Raises
    ------
    OutputError
        Existing dataset without ``resume``/``force``, mismatched resume, another process
        writing the dataset, unwritable directory, full disk (no partial file is left
        behind). The refusals that need no frame plan come before it.
    ConfigError
        The producer refuses the scenario (memory, an underground camera...): raised before
        anything is written, so even with ``force`` an existing dataset stays as it was.
    GenerationError
        A frame failed; frames already done are kept for ``--resume``.

    Notes
    -----
    One process holds the dataset (:class:`~lunarsim.datasets.atomic.DirLock`) and every
    rename into it is fenced by that process' identity
    (:class:`~lunarsim.datasets.atomic.WriteFence`). The dataset becomes complete in one
    atomic step (:func:`finalize`).
    """
    from .parallel import check_options

    check_options(workers, threads, scheduler)
    root = Path(out_dir)
    state = _dir_state(root)
    if state == "foreign":
        raise OutputError(
            f"-o {root}: the directory is not empty and holds no lunarsim dataset "
            f"({mf.MANIFEST_NAME} missing); choose a new or empty directory"
        )
    with contextlib.ExitStack() as held:
        if state != "absent":  # a dataset another run is writing is refused before any work
            held.enter_context(DirLock(root))
        return _generate(root, state, scenario, held, producer=producer, frames=frames, workers=workers,
                         scheduler=scheduler, threads=threads, resume=resume, force=force,
                         progress=progress, fsync=fsync)


def _generate(root: Path, state: str, scenario, held: contextlib.ExitStack, *, producer, frames, workers,
              scheduler, threads, resume, force, progress, fsync) -> GenerateResult:
    from .parallel import FrameRunner

    existing = mf.read(root) if state == "dataset" else None
    _refuse_existing(root, existing, resume=resume, force=force)  # before any costly step
    if existing is not None and producer is None and resume:
        producer = existing.get("producer", {}).get("name")
    producer = producer or DEFAULT_PRODUCER
    prod = load_producer(producer)
    if existing is not None and resume and not force:
        check_resumable(existing, _identity(scenario, producer, prod), root)
        if existing.get("status") == "complete":
            log.info("%s: already complete", root)
            n = int(existing.get("n_frames") or 0)
            return GenerateResult(root, n, 0, n, True)
    # Everything that can be checked or computed before writing is done before the first
    # write: a refused scenario leaves the directory (and any dataset in it, even with
    # --force) untouched.
    check_producer(prod, scenario)
    n_seq = _n_frames(prod, scenario, producer)
    if frames is None and resume and existing is not None and existing.get("selection"):
        sel = existing["selection"]
        frames = (sel["start"], sel["stop"])
    start, stop = resolve_selection(frames, n_seq)
    head = mf.header(
        scenario, producer_name=producer, producer_version=producer_version(prod),
        start=start, stop=stop, sequence_frames=n_seq,
    )
    if existing is not None and resume and not force:
        check_resumable(existing, head, root)
    with FrameRunner(prod, producer_spec(producer), scenario, _todo_estimate(root, start, stop, existing, force),
                     workers=workers, scheduler=scheduler, threads=threads) as runner:
        # (pool workers start up now, while this process computes the static tables)
        keep_static = existing is not None and not force and read_static_marker(root) is not None
        tables = None if keep_static else static_tables(prod, scenario, start, stop)
        return _locked(root, state, existing, head, prod, scenario, start, stop, held=held, runner=runner,
                       tables=tables, force=force, progress=progress, fsync=fsync)


def _todo_estimate(root: Path, start: int, stop: int, existing, force: bool) -> int:
    """Frames a run will produce (for the worker count): the selection minus done markers."""
    if existing is None or force:
        return stop - start
    if completion_interrupted(root, existing):
        return 0
    return max(0, stop - start - len(list((root / DONE_DIR).glob("0*.json"))))


def _locked(root, state, existing, head, prod, scenario, start, stop, *, held, runner, tables, force,
            progress, fsync) -> GenerateResult:
    """Take the dataset (lock unless held since the start, fence, --force clearing) and run."""
    if state == "absent":
        make_dirs(root)
        held.enter_context(DirLock(root))
        if _dir_state(root) != "empty":
            raise OutputError(f"-o {root}: filled by another process while this run was preparing; run again")
    fence = WriteFence.take_over(root / WORK_DIR, fsync=fsync)  # fence out any older writer
    if force and existing is not None:
        _clear_dataset(root)
        existing = None
        fence = WriteFence.take_over(root / WORK_DIR, fsync=fsync)
    return _run(root, head, existing, prod, scenario, start, stop, fence=fence, tables=tables,
                runner=runner, progress=progress, fsync=fsync)


def _refuse_existing(root: Path, existing: Mapping[str, Any] | None, *, resume: bool, force: bool) -> None:
    if existing is None or force or resume:
        return
    if existing.get("status") == "complete":
        raise OutputError(
            f"-o {root}: holds a finished dataset ({existing.get('n_frames')} frames); "
            "it is never overwritten: use --force to replace it"
        )
    raise OutputError(
        f"-o {root}: holds an unfinished dataset; use --resume to finish it or --force to start over"
    )


def _identity(scenario, producer: str, prod) -> dict[str, Any]:
    """The part of the manifest header a resume must match, known without the frame plan."""
    return {"scenario": mf.scenario_tree(scenario), "scenario_sha256": mf.scenario_sha256(scenario),
            "producer": {"name": producer, "version": producer_version(prod)},
            "versions": mf.package_versions()}  # fmt: skip


def check_producer(prod, scenario) -> None:
    """The producer's own checks of a scenario (``check(scenario)``, optional): what would
    fail only later, once files were written (memory...)."""
    check = getattr(prod, "check", None)
    if callable(check):
        check(scenario)


def static_tables(prod, scenario, start: int, stop: int):
    """``produce_static``, given the frame selection when the producer takes ``frames=``."""
    import inspect

    try:
        takes = "frames" in inspect.signature(prod.produce_static).parameters
    except (TypeError, ValueError):  # pragma: no cover - builtins without a signature
        takes = False
    return prod.produce_static(scenario, frames=(start, stop)) if takes else prod.produce_static(scenario)


def _run(root, head, existing, prod, scenario, start, stop, *, fence, tables, runner, progress,
         fsync) -> GenerateResult:
    remove_temp_files(root)
    indices = list(range(start, stop))
    if existing is not None and completion_interrupted(root, existing):
        _commit(root, {**existing, "status": "complete"}, fence=fence, fsync=fsync)
        log.info("%s: finished the interrupted completion", root)
        return GenerateResult(root, len(indices), 0, len(indices), True)
    make_dirs(root / DONE_DIR)
    static = read_static_marker(root)
    done = read_markers(root, indices)
    reused = len(done)
    mf.write(root, assemble_manifest(head, indices, done, static), fsync=fsync)
    if static is None:
        static = write_static(root, tables if tables is not None else static_tables(prod, scenario, start, stop),
                              fsync=fsync)
    todo = [i for i in indices if i not in done]
    try:
        for entries in runner.run(root, todo, progress=progress, total=len(indices), initial=reused,
                                  fsync=fsync, fence=fence):
            for e in entries:
                done[e["index"]] = e
    except BaseException:
        runner.close(ok=False)  # the workers stop (after their current frame) before the clean-up
        with contextlib.suppress(Exception):
            remove_temp_files(root)
            mf.write(root, assemble_manifest(head, indices, read_markers(root, indices), static), fsync=fsync)
        raise
    done = read_markers(root, indices)  # the markers on disk are the truth
    missing = [i for i in indices if i not in done]
    if missing:
        raise GenerationError(f"{root}: frames {missing[:10]} have no done marker after the run")
    finalize(root, head, indices, done, static, fsync=fsync, fence=fence)
    return GenerateResult(root, len(indices), len(todo), reused, True)


def _remove_work_dir(root: Path) -> None:
    with contextlib.suppress(FileNotFoundError):
        shutil.rmtree(root / WORK_DIR)


def progress_default() -> bool:
    """Show a progress bar when stderr is a terminal."""
    return bool(getattr(sys.stderr, "isatty", lambda: False)())
