"""Atomic, pickle-free files of a run directory: .npz checkpoints (nested keys ``a/b/c``, metadata
as JSON in ``__meta__``), JSON and CSV, each written to a temporary file and renamed over the target."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from gpskit._arrays import _put
from gpskit._files import atomic_write_bytes  # noqa: F401  (part of this module's API)


class RunDirError(ValueError):
    """A run directory or one of its files is missing or unreadable."""


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def require_run_dir(path: Path) -> None:
    """Refuse a RUN argument that is not a directory, saying whether it is missing or a file."""
    path = Path(path)
    if not path.is_dir():
        raise RunDirError(f"{path}: " + ("is a file, not a run directory" if path.exists() else "run directory not found"))


def read_json(path: Path, what: str | None = None) -> Any:
    """The file's JSON value; given ``what``, refused unless it is an object (``what`` names it)."""
    path = Path(path)
    if not path.is_file():
        raise RunDirError(f"{path}: file not found")
    try:
        value = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise RunDirError(f"{path}: not valid JSON ({err})") from None
    if what and not isinstance(value, dict):
        raise RunDirError(f"{path}: expected a JSON object ({what}), got {json.dumps(value)[:40]}")
    return value


def flatten(tree: dict, prefix: str = "") -> dict[str, np.ndarray]:
    """{'a': {'b': arr}} -> {'a/b': arr}; None values are dropped."""
    out: dict[str, np.ndarray] = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(flatten(value, f"{prefix}{key}/"))
        elif value is not None:
            out[f"{prefix}{key}"] = np.asarray(value)
    return out


def unflatten(flat: dict[str, np.ndarray]) -> dict:
    """{'a/b': arr} -> {'a': {'b': arr}}."""
    tree: dict = {}
    for key, value in flat.items():
        _put(tree, key, value)
    return tree


def save_npz(path: Path, arrays: dict, meta: dict | None = None) -> None:
    """Write a nested dict of arrays (and JSON-able ``meta``) atomically as .npz."""
    flat = flatten(arrays)
    if meta is not None:
        flat["__meta__"] = np.array(json.dumps(meta))
    buf = io.BytesIO()
    np.savez(buf, **flat)
    atomic_write_bytes(path, buf.getvalue())


#: Most bytes the arrays of one .npz may expand to (a run's checkpoints are tens of MB): a small
#: crafted file must not allocate gigabytes.
MAX_NPZ_BYTES = 512 * 2 ** 20


def load_npz(path: Path, max_bytes: int = MAX_NPZ_BYTES) -> tuple[dict, dict]:
    """Read a file written by :func:`save_npz`; returns (nested arrays, meta)."""
    path = Path(path)
    if not path.is_file():
        raise RunDirError(f"{path}: checkpoint not found")
    try:
        with np.load(path, allow_pickle=False) as data:
            expanded = sum(info.file_size for info in data.zip.infolist())
            if expanded > max_bytes:
                raise RunDirError(f"{path}: its arrays expand to {expanded / 2 ** 20:.0f} MiB, more than the "
                                  f"{max_bytes / 2 ** 20:.0f} MiB a gpskit file holds")
            flat = {k: data[k] for k in data.files}
    except RunDirError:
        raise
    except Exception as err:  # zipfile/ValueError/OSError: all mean a corrupt file
        raise RunDirError(f"{path}: not a readable checkpoint ({type(err).__name__}: {err})") from None
    meta = json.loads(str(flat.pop("__meta__"))) if "__meta__" in flat else {}
    return unflatten(flat), meta


def write_csv(path: Path, rows: Iterable[dict]) -> None:
    atomic_write_text(path, csv_text(rows))


def csv_text(rows: Iterable[dict]) -> str:
    """The text :func:`write_csv` writes: a header of every row's keys, in order of appearance."""
    rows = list(rows)
    buf = io.StringIO()
    if rows:
        writer = csv.DictWriter(buf, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
        writer.writeheader()
        writer.writerows(rows)
    return buf.getvalue()


def read_csv(path: Path) -> list[dict]:
    path = Path(path)
    if not path.is_file():
        raise RunDirError(f"{path}: file not found")
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except (UnicodeDecodeError, csv.Error) as err:
        raise RunDirError(f"{path}: not a readable CSV file ({err})") from None
    return [{k: _parsed(v) for k, v in r.items()} for r in rows]


def _parsed(text):
    """A CSV field as an int, else a float, else the text as it is."""
    for kind in (int, float):
        with contextlib.suppress(TypeError, ValueError):
            return kind(text)
    return text


def remove_orphan_temporaries(directory: Path) -> list[Path]:
    """Delete the temporary files of atomic writes that a kill interrupted (``.NAME.*.tmp``)
    in ``directory`` and its subdirectories; returns what was removed."""
    removed = [tmp for tmp in Path(directory).rglob(".*.tmp") if tmp.is_file() and not tmp.is_symlink()]
    for tmp in removed:
        tmp.unlink()
    return removed


def inside(directory: Path, path: Path) -> Path:
    """``path``, after checking that writing it stays inside ``directory``: no component between
    them is a symbolic link that leads out (``plots`` or ``samples`` linked elsewhere)."""
    directory, path = Path(directory), Path(path)
    root = directory.resolve()
    parent = path.parent.resolve()
    if parent != root and root not in parent.parents:
        raise RunDirError(f"{path.parent}: leads outside the run directory {directory} (a symbolic "
                          "link?); gpskit writes only inside it")
    return path


def check_writable(path: Path) -> None:
    """Refuse, before any work, a target that cannot be written: a directory in its place, or a
    folder where no file can be created (read-only, no permission)."""
    path = Path(path)
    if path.is_dir():
        raise RunDirError(f"{path}: is a directory; cannot write the file there")
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    except OSError as err:
        raise RunDirError(f"{path.parent}: cannot write there ({err.strerror or err})") from None
    os.close(fd)
    os.unlink(tmp)
