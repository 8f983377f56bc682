"""The result store of a study run: one parquet part per completed batch, and a manifest.

Layout of a results directory::

    manifest.json          # which study, which parts are complete (the source of truth)
    parts/p00000-b00000.parquet   # point 0, batch 0: the outcome rows of that batch
    parts/p00000-b00001.parquet
    ...
    episodes.parquet       # the whole table, written when the run completes
    study.toml, summary.md

Every file is written to a temporary name in its directory and renamed with
:func:`os.replace`, which is atomic on POSIX: a reader, or a run killed at any
instant (``SIGKILL`` included), sees either the old file or the new one, never a
half-written one. A part is written first and the manifest rewritten after it, so a
part the manifest does not list (the run died between the two renames) is simply
run again on resume and overwritten. In a distributed run
(:mod:`asal_batch.study.distributed`) the workers write the parts
(:func:`write_part_file`) and the client alone rewrites the manifest
(:meth:`ResultStore.record_part`): the manifest has one writer.

Read a run's results with :func:`load_results` (one call; it checks the manifest).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pandas as pd

MANIFEST = "manifest.json"
PARTS = "parts"
#: Bumped when the layout changes, so an old directory is refused rather than misread.
FORMAT = 1


class StoreError(ValueError):
    """A results directory that cannot be used as asked (another study, a changed study)."""


def atomic_write(path: str | os.PathLike, write: Callable[[str], None]) -> None:
    """Write a file through a temporary name in the same directory, then rename it.

    Args:
        path: The final path.
        write: Function writing the file to the path it is given.
    """
    path = os.fspath(path)
    folder = os.path.dirname(path) or "."
    tmp = os.path.join(folder, f".{os.path.basename(path)}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        write(tmp)
        # fsync before the rename: after a power cut the name must not point at
        # blocks that never reached the disk (a kill alone would not need it).
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """:func:`atomic_write` of a UTF-8 text file."""
    def write(p: str) -> None:
        with open(p, "w", encoding="utf-8") as fh:
            fh.write(text)

    atomic_write(path, write)


def _canonical(value: Any) -> Any:
    # JSON has no tuples and would write floats in its own way; repr keeps every bit.
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return [_canonical(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _canonical(v) for k, v in value.items()}
    return value


def study_identity(study, batch_size: int) -> dict:
    """Everything that decides a run's outcome table, as a JSON-ready dict.

    Not the file's text: editing a comment does not change the results, so it does
    not stop a resume; changing any value (or the assembly script's contents) does.

    Args:
        study: The :class:`~asal_batch.study.config.Study`.
        batch_size: The batch size the run uses (parts are per batch).
    """
    script = None
    if study.script is not None:
        script = hashlib.sha256(Path(study.script).read_bytes()).hexdigest()
    identity = {
        "name": study.name, "seed": study.seed, "episodes": study.episodes, "installs": study.installs,
        "backend": study.backend, "batch_size": batch_size, "script_sha256": script,
        "config": dataclasses.asdict(study.config), "points": study.points(),
    }
    if getattr(study, "noise_params", None) is not None:
        # Only when set, so that the hash of a study without one is what it was.
        identity["noise_params_sha256"] = hashlib.sha256(Path(study.noise_params).read_bytes()).hexdigest()
    return _canonical(identity)


def study_hash(study, batch_size: int) -> str:
    """SHA-256 of :func:`study_identity`: the key a resumed run must match."""
    text = json.dumps(study_identity(study, batch_size), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def part_name(point: int, batch: int) -> str:
    """File name of the part of ``point``, ``batch`` (under ``parts/``)."""
    return f"p{point:05d}-b{batch:05d}.parquet"


def write_part_file(root: str | os.PathLike, point: int, batch: int, df: pd.DataFrame) -> dict:
    """Write the part file of one batch atomically, without touching the manifest.

    :meth:`ResultStore.write_part` is this followed by :meth:`ResultStore.record_part`;
    a distributed worker calls this alone and returns the entry to the client.

    Args:
        root: Results directory (its ``parts/`` must exist).
        point: Study point index.
        batch: Batch index within the point.
        df: The batch's real rows (padding dropped).

    Returns:
        The manifest entry of the part: ``point``, ``batch``, ``file``, ``rows`` and
        ``episodes`` (first and last episode index).
    """
    name = part_name(point, batch)
    atomic_write(Path(root) / PARTS / name, lambda p: df.to_parquet(p, index=False))
    return {"point": int(point), "batch": int(batch), "file": name, "rows": len(df),
            "episodes": [int(df["episode"].min()), int(df["episode"].max())]}


def is_empty_dir(path: str | os.PathLike) -> bool:
    """True when ``path`` does not exist or is a directory with nothing in it."""
    return not os.path.exists(path) or (os.path.isdir(path) and not os.listdir(path))


class ResultStore:
    """A results directory being filled by one run.

    Use :meth:`create` for a fresh run and :meth:`resume` to continue one.
    """

    def __init__(self, root: str | os.PathLike, manifest: dict):
        self.root = Path(root)
        self.manifest = manifest
        self._done = {(p["point"], p["batch"]): p for p in manifest["parts"]}

    @classmethod
    def create(cls, root, name: str, digest: str, n_points: int, n_batches: int, n_rows: int) -> ResultStore:
        """Start a store in an empty (or new) directory and write its manifest.

        Args:
            root: Results directory.
            name: Study name.
            digest: :func:`study_hash` of the study.
            n_points: Study points.
            n_batches: Batches per point.
            n_rows: Episodes per point.
        """
        root = Path(root)
        (root / PARTS).mkdir(parents=True, exist_ok=True)
        manifest = {"format": FORMAT, "study": name, "study_hash": digest, "points": n_points,
                    "batches_per_point": n_batches, "episodes_per_point": n_rows, "parts": []}
        store = cls(root, manifest)
        store._write_manifest()
        return store

    @classmethod
    def open(cls, root) -> ResultStore:
        """Open an existing store (read its manifest, check its format)."""
        root = Path(root)
        manifest = read_manifest(root)
        return cls(root, manifest)

    @classmethod
    def resume(cls, root, name: str, digest: str) -> ResultStore:
        """Open a store to continue the run of the same study.

        Raises:
            StoreError: When the directory has no manifest, holds another study, or
                the study changed since the run started.
        """
        store = cls.open(root)
        held = store.manifest.get("study")
        if held != name:
            raise StoreError(f"{root} holds results of study {held!r}, not {name!r}; "
                             "choose another --out for this study")
        if store.manifest.get("study_hash") != digest:
            raise StoreError(f"the study {name!r} changed since the run in {root} started (study hash "
                             f"{store.manifest.get('study_hash', '?')[:12]} there, {digest[:12]} now); "
                             "resuming would mix two studies in one table: restore the study file, "
                             "or run it afresh with another --out")
        return store

    def _write_manifest(self) -> None:
        self.manifest["parts"] = sorted(self._done.values(), key=lambda p: (p["point"], p["batch"]))
        atomic_write_text(self.root / MANIFEST, json.dumps(self.manifest, indent=1) + "\n")

    def has(self, point: int, batch: int) -> bool:
        """True when the part of ``point``, ``batch`` is complete."""
        return (point, batch) in self._done

    @property
    def n_parts(self) -> int:
        """Completed parts."""
        return len(self._done)

    def read_part(self, point: int, batch: int) -> pd.DataFrame:
        """The rows of a completed part."""
        return pd.read_parquet(self.root / PARTS / self._done[(point, batch)]["file"])

    def write_part(self, point: int, batch: int, df: pd.DataFrame) -> None:
        """Store the rows of one batch: part file first, then the manifest that lists it."""
        self.record_part(point, batch, write_part_file(self.root, point, batch, df))

    def record_part(self, point: int, batch: int, meta: dict) -> None:
        """List a part file that is already in ``parts/`` in the manifest.

        For a run whose parts are written by other processes (the workers of a
        distributed run, :mod:`asal_batch.study.distributed`): each writes its part
        with :func:`write_part_file` and hands back the entry, and this store, the
        manifest's one writer, records it.

        Args:
            point: Study point index.
            batch: Batch index within the point.
            meta: The entry :func:`write_part_file` returned.

        Raises:
            StoreError: When the entry is of another part or outside the run's layout.
                (The file itself is not looked up: on NFS a name another host just
                created may be invisible here for a while.)
        """
        m = self.manifest
        if not (0 <= point < m["points"] and 0 <= batch < m["batches_per_point"]):
            raise StoreError(f"part (point {point}, batch {batch}) is outside this run "
                             f"({m['points']} points x {m['batches_per_point']} batches)")
        if (meta.get("point"), meta.get("batch"), meta.get("file")) != (point, batch, part_name(point, batch)):
            raise StoreError(f"the entry {meta!r} is not of part (point {point}, batch {batch})")
        self._done[(point, batch)] = {"point": int(point), "batch": int(batch), "file": meta["file"],
                                      "rows": int(meta["rows"]), "episodes": [int(e) for e in meta["episodes"]]}
        self._write_manifest()

    def complete(self) -> bool:
        """True when every batch of every point is stored."""
        m = self.manifest
        return len(self._done) == m["points"] * m["batches_per_point"]


def read_manifest(root: str | os.PathLike) -> dict:
    """The manifest of a results directory, checked for its format.

    Raises:
        StoreError: When there is none, or it is unreadable or of another format.
    """
    path = Path(root) / MANIFEST
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise StoreError(f"{root} holds no {MANIFEST}: it is not the results directory of a study run") from None
    except (OSError, ValueError) as exc:
        raise StoreError(f"cannot read {path}: {exc}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise StoreError(f"{path} is not a manifest of format {FORMAT}")
    return manifest


def load_results(root: str | os.PathLike, allow_partial: bool = False) -> pd.DataFrame:
    """The outcome table of a study run, from its parts.

    The one call to read results, complete or not: it concatenates the parts the
    manifest lists in (point, episode) order and drops nothing.

    Args:
        root: Results directory (``results/<study name>``).
        allow_partial: Accept a run that has not finished (its completed parts).

    Returns:
        One row per episode, ``point`` and ``episode`` columns included, sorted by
        (point, episode), with a fresh index.

    Raises:
        StoreError: When the manifest is missing or foreign, a listed part is missing
            or holds another number of rows than the manifest says, an episode
            appears twice, or the run is incomplete and ``allow_partial`` is false.
    """
    root = Path(root)
    manifest = read_manifest(root)
    parts = manifest["parts"]
    expected = manifest["points"] * manifest["batches_per_point"]
    if len(parts) < expected and not allow_partial:
        raise StoreError(f"{root}: the run is incomplete ({len(parts)} of {expected} batches); "
                         "continue it with asal-batch run STUDY.toml --resume, or pass allow_partial=True")
    frames = []
    for entry in sorted(parts, key=lambda p: (p["point"], p["batch"])):
        path = root / PARTS / entry["file"]
        try:
            df = pd.read_parquet(path)
        except FileNotFoundError:
            raise StoreError(f"{root}: part {entry['file']} is listed in the manifest but missing") from None
        if len(df) != entry["rows"]:
            raise StoreError(f"{root}: part {entry['file']} holds {len(df)} rows; the manifest says {entry['rows']}")
        frames.append(df)
    if not frames:
        raise StoreError(f"{root}: no batch has completed yet")
    df = pd.concat(frames, ignore_index=True)
    # Parts are already in this order; the sort makes the order a promise, and a
    # stable one, whatever order the parts were completed or listed in.
    df = df.sort_values(["point", "episode"], kind="stable").reset_index(drop=True)
    dup = df.duplicated(["point", "episode"])
    if dup.any():
        first = df.loc[dup, ["point", "episode"]].iloc[0]
        raise StoreError(f"{root}: episode {int(first.episode)} of point {int(first.point)} appears twice")
    return df
