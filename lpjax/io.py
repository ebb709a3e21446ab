"""Safe file input/output: atomic writes, staged output folders, pickle-free loading.

Every file lpjax writes goes through this module, so that an interrupted run
(Ctrl-C, ``kill``, a full disk, an exception half way) never leaves a truncated
file behind and a second run never mixes its files with an earlier run's:

* :func:`atomic_writer` writes into a temporary file in the *same* folder,
  flushes and ``fsync``\\ s it, then ``os.replace``\\ s it over the target (an
  atomic rename on POSIX); on any exception the temporary file is removed and the
  target is untouched.
* :func:`staged_dir` builds a whole output folder in a fresh temporary folder
  beside it and swaps it in only when everything was written.
* :func:`load_npz`, :func:`load_npy` and :func:`load_poses` read arrays with
  ``allow_pickle=False``: loading data never executes code.

Errors about user files raise :class:`InputError` (a ``ValueError``) with one line
naming the file, what was wrong and what is allowed.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
import zipfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

#: Name of the marker file that identifies a folder written by lpjax. Only folders
#: that are empty or carry this marker are ever replaced by :func:`staged_dir`.
MARKER = ".lpjax-output"

#: Largest array file :func:`load_npz` / :func:`load_npy` / :func:`load_poses` read.
MAX_ARRAY_FILE_BYTES = 2 * 1024**3


def _umask() -> int:
    old = os.umask(0o022)
    os.umask(old)
    return old


# mkstemp/mkdtemp create private (0600/0700) files; results should get the
# permissions an ordinary open() would give them.
_FILE_MODE = 0o666 & ~_umask()
_DIR_MODE = 0o777 & ~_umask()


class InputError(ValueError):
    """A user-supplied file or folder is unusable; the message names it."""


# --------------------------------------------------------------------------- writing


@contextlib.contextmanager
def atomic_writer(path: str | os.PathLike[str], mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path``; on success rename it onto ``path``.

    Args:
        path: the final file name. Its folder must exist.
        mode: ``"wb"`` (binary) or ``"w"`` (text, UTF-8).

    Yields:
        The open temporary file. Write everything into it; when the ``with`` block
        ends normally the data is flushed, ``fsync``-ed and atomically renamed onto
        ``path``. If the block raises (including ``KeyboardInterrupt``) the
        temporary file is deleted and ``path`` keeps its previous content.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"mode: must be 'wb' or 'w', got {mode!r}")
    path = Path(path)
    # Same folder as the target: os.replace is only atomic within one file system.
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        kw = {} if mode == "wb" else {"encoding": "utf-8", "newline": "\n"}
        with os.fdopen(fd, mode, **kw) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A temporary path beside ``path`` (same suffix) for writers that want a file name.

    Yields the temporary path; when the ``with`` block ends normally the file is
    renamed onto ``path``, otherwise it is deleted. Used for writers that open the
    file themselves (e.g. matplotlib's GIF writer, which picks the format from the
    suffix).
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}", dir=path.parent
    )
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_writer`)."""
    with atomic_writer(path, "wb") as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    with atomic_writer(path, "w") as f:
        f.write(text)
    return Path(path)


def json_safe(obj: Any) -> Any:
    """Convert ``obj`` into plain JSON data.

    NumPy/JAX scalars and arrays become Python numbers and lists, tuples become
    lists, paths become strings, and non-finite floats become ``None`` (JSON has no
    NaN or infinity; ``null`` says "no number" honestly instead of writing an
    invalid file).
    """
    if isinstance(obj, Mapping):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (str, bool)) or obj is None:
        return obj
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, int) and not isinstance(obj, bool):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if hasattr(obj, "__array__") or isinstance(obj, np.generic):
        a = np.asarray(obj)
        if a.dtype == np.bool_:
            return a.tolist()
        if np.issubdtype(a.dtype, np.integer):
            return a.tolist()
        if np.issubdtype(a.dtype, np.floating):
            return json_safe(a.astype(np.float64).tolist())
        if a.dtype.kind in "US":
            return a.tolist()
    raise TypeError(f"json_safe: cannot convert {type(obj).__name__} to JSON")


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write ``json_safe(obj)`` as indented JSON (strict: no NaN literals), atomically."""
    text = json.dumps(json_safe(obj), indent=2, allow_nan=False, sort_keys=False)
    return atomic_write_text(path, text + "\n")


def atomic_savez(path: str | os.PathLike[str], **arrays: Any) -> Path:
    """``np.savez_compressed`` to ``path`` atomically; object arrays are refused.

    Object arrays would need pickle to read back, which :func:`load_npz` refuses,
    so they are rejected here rather than written and then unreadable.
    """
    clean = {}
    for k, v in arrays.items():
        a = np.asarray(v)
        if a.dtype == object:
            raise TypeError(f"atomic_savez: array {k!r} has dtype object (would need pickle)")
        clean[k] = a
    with atomic_writer(path, "wb") as f:
        np.savez_compressed(f, **clean)
    return Path(path)


def save_figure(fig: Any, path: str | os.PathLike[str], dpi: int = 110) -> Path:
    """Save a matplotlib figure as PNG atomically."""
    with atomic_writer(path, "wb") as f:
        fig.savefig(f, format="png", dpi=dpi)
    return Path(path)


def _is_replaceable(d: Path) -> bool:
    return d.is_dir() and (not any(d.iterdir()) or (d / MARKER).is_file())


@contextlib.contextmanager
def staged_dir(final: str | os.PathLike[str]) -> Iterator[Path]:
    """Build an output folder in a temporary folder beside ``final``, then swap it in.

    The swap renames an existing ``final`` aside, renames the new folder onto
    ``final`` and deletes the old one, so a reader sees either the complete old
    run or the complete new run, never a mixture. A ``MARKER`` file is written
    into the new folder. If the ``with`` block raises (or is interrupted), the
    temporary folder is deleted and ``final`` is left exactly as it was.

    Only an empty folder or one that carries the marker (written by an earlier
    lpjax run) is replaced; any other existing path raises :class:`InputError`,
    so ``--out ~`` cannot delete a home folder.

    Yields:
        The temporary folder to write into.
    """
    final = Path(final)
    if final.exists() and not _is_replaceable(final):
        kind = "folder" if final.is_dir() else "file"
        raise InputError(
            f"{final}: exists and is a {kind} not written by lpjax (no {MARKER} marker); "
            "choose a new or empty --out folder, or remove it"
        )
    parent = final.parent
    if not parent.is_dir():
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise InputError(f"{parent}: cannot create output folder: {e.strerror}") from None
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=parent))
    except OSError as e:
        raise InputError(f"{parent}: cannot write here: {e.strerror}") from None
    try:
        yield tmp
        (tmp / MARKER).write_text("written by lpjax; safe to replace by the next lpjax run\n")
        os.chmod(tmp, _DIR_MODE)
        old = None
        if final.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{final.name}.old-", dir=parent))
            os.rmdir(old)
            os.replace(final, old)
        os.replace(tmp, final)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# --------------------------------------------------------------------------- reading


def _check_file(path: Path, what: str) -> None:
    if not path.exists():
        raise InputError(f"{path}: no such file ({what})")
    if not path.is_file():
        raise InputError(f"{path}: not a regular file ({what})")
    size = path.stat().st_size
    if size > MAX_ARRAY_FILE_BYTES:
        raise InputError(
            f"{path}: file is {size} bytes; at most {MAX_ARRAY_FILE_BYTES} bytes allowed"
        )


_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGIC = b"PK\x03\x04"
_EMPTY_ZIP = b"PK\x05\x06"


def _magic(path: Path) -> bytes:
    with open(path, "rb") as fh:
        return fh.read(6)


def load_npz(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Read every array of an ``.npz`` file into memory (``allow_pickle=False``).

    Raises:
        InputError: missing file, not an npz archive, or an array that needs pickle.
    """
    path = Path(path)
    _check_file(path, "expected an .npz archive")
    head = _magic(path)
    if head.startswith(_NPY_MAGIC):
        raise InputError(f"{path}: is a single .npy array, expected an .npz archive")
    if not (head.startswith(_ZIP_MAGIC) or head.startswith(_EMPTY_ZIP)):
        # anything else np.load would try to unpickle: refuse before that
        raise InputError(f"{path}: not a readable .npz archive (not a zip file)")
    try:
        # our own handle: np.load leaks its file when the archive is corrupt
        with open(path, "rb") as fh:
            z = np.load(fh, allow_pickle=False)
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise InputError(f"{path}: is a single .npy array, expected an .npz archive")
            with z:
                return {k: z[k] for k in z.files}
    except InputError:
        raise
    except ValueError as e:
        if "pickle" in str(e).lower():
            raise InputError(
                f"{path}: contains object arrays that need pickle; refused (allow_pickle=False)"
            ) from None
        raise InputError(f"{path}: not a readable .npz archive: {e}") from None
    except (OSError, zipfile.BadZipFile, EOFError) as e:
        raise InputError(f"{path}: not a readable .npz archive: {e}") from None


def load_npy(path: str | os.PathLike[str]) -> np.ndarray:
    """Read one ``.npy`` array (``allow_pickle=False``)."""
    path = Path(path)
    _check_file(path, "expected an .npy array")
    head = _magic(path)
    if head.startswith(_ZIP_MAGIC) or head.startswith(_EMPTY_ZIP):
        raise InputError(f"{path}: is an .npz archive, expected a single .npy array")
    if not head.startswith(_NPY_MAGIC):
        raise InputError(f"{path}: not a readable .npy array (no NUMPY header)")
    try:
        with open(path, "rb") as fh:
            a = np.load(fh, allow_pickle=False)
            if isinstance(a, np.lib.npyio.NpzFile):
                a.close()
                raise InputError(f"{path}: is an .npz archive, expected a single .npy array")
    except InputError:
        raise
    except ValueError as e:
        if "pickle" in str(e).lower():
            raise InputError(
                f"{path}: contains an object array that needs pickle; refused (allow_pickle=False)"
            ) from None
        raise InputError(f"{path}: not a readable .npy array: {e}") from None
    except (OSError, EOFError) as e:
        raise InputError(f"{path}: not a readable .npy array: {e}") from None
    return a


POSE_COLUMNS = ("x", "y", "z", "qw", "qx", "qy", "qz")


def _read_csv(path: Path) -> np.ndarray:
    """Numbers from a CSV file: commas or whitespace, '#' comments, an optional header.

    Parsed by ``np.loadtxt`` (C speed, no per-row Python objects), so a file of
    10^7 poses costs about as much memory as the array it holds.
    """
    header, delimiter, first = 0, None, None
    with open(path, encoding="utf-8", errors="strict") as fh:
        for ln in fh:
            body = ln.split("#", 1)[0].strip()
            if not body:
                header += 1
                continue
            first = body
            break
    if first is None:
        raise InputError(f"{path}: no data rows; expected N rows of {', '.join(POSE_COLUMNS)}")
    delimiter = "," if "," in first else None
    try:
        [float(c) for c in first.replace(",", " ").split()]
    except ValueError:
        header += 1  # one header line is allowed
    try:
        a = np.loadtxt(
            path, delimiter=delimiter, comments="#", skiprows=header, ndmin=2, dtype=np.float64
        )
    except ValueError as e:
        msg = " ".join(str(e).split())
        raise InputError(
            f"{path}: expected rows of 7 numbers separated by commas or spaces: {msg}"
        ) from None
    if a.shape[0] == 0:
        raise InputError(f"{path}: no data rows; expected N rows of {', '.join(POSE_COLUMNS)}")
    return a


def load_poses(path: str | os.PathLike[str], max_rows: int = 100_000_000) -> np.ndarray:
    """Read poses, shape (N, 7) rows ``x y z qw qx qy qz``, from ``.npy`` or ``.csv``.

    Quaternions are scalar first (w, x, y, z) and must be unit length within 1e-6
    (they are then renormalised); all values must be finite.

    Raises:
        InputError: wrong suffix, shape, non-finite values or non-unit quaternions;
            the message gives the first offending row.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".npy", ".csv"):
        raise InputError(f"{path}: pose file must end in .npy or .csv, got {suffix or 'none'!r}")
    _check_file(path, "pose file")
    if suffix == ".npy":
        a = load_npy(path)
    else:
        try:
            a = _read_csv(path)
        except UnicodeDecodeError:
            raise InputError(f"{path}: not a UTF-8 text file") from None
    if a.dtype.kind not in "fiu":
        raise InputError(f"{path}: expected a numeric array, got dtype {a.dtype}")
    if a.ndim != 2 or a.shape[1] != 7:
        raise InputError(
            f"{path}: expected shape (N, 7) with columns {' '.join(POSE_COLUMNS)}, "
            f"got shape {a.shape}"
        )
    if a.shape[0] == 0:
        raise InputError(f"{path}: no poses (N = 0)")
    if a.shape[0] > max_rows:
        raise InputError(f"{path}: {a.shape[0]} poses; at most {max_rows} allowed")
    a = a.astype(np.float64)
    bad = ~np.isfinite(a).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(f"{path}: row {i}: non-finite value; all 7 columns must be finite")
    norm = np.linalg.norm(a[:, 3:], axis=1)
    off = np.abs(norm - 1.0) > 1e-6
    if off.any():
        i = int(np.argmax(off))
        raise InputError(
            f"{path}: row {i}: quaternion (qw, qx, qy, qz) must have unit norm within 1e-6, "
            f"got |q| = {norm[i]:.9g}"
        )
    a[:, 3:] /= norm[:, None]
    return a


def read_json(path: str | os.PathLike[str]) -> Any:
    """Parse a JSON file (no code execution), with a one-line error naming the file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: not valid JSON: {e}") from None


__all__ = [
    "MARKER",
    "InputError",
    "atomic_path",
    "atomic_savez",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "atomic_writer",
    "json_safe",
    "load_npy",
    "load_npz",
    "load_poses",
    "read_json",
    "save_figure",
    "staged_dir",
]
