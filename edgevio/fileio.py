"""Atomic outputs and validated inputs shared by every command.

Every artefact is written to a temporary file in the destination directory and renamed
into place, so a failed run never leaves a half-written file nor destroys a good one.
Loading helpers turn unreadable inputs into UserError with one sentence.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import stat
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from edgevio.errors import UserError


def check_writable(path: str | os.PathLike, is_dir: bool = False) -> None:
    """Fail early, with one sentence, where an output could not be written."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    what = "directory " if is_dir else ""
    if not parent.is_dir():
        raise UserError(f"cannot write {what}{path}: directory {parent} does not exist.")
    if not os.access(parent, os.W_OK):
        raise UserError(f"cannot write {what}{path}: directory {parent} is not writable.")
    if is_dir and path.exists() and not path.is_dir():
        raise UserError(f"cannot write directory {path}: a file of that name exists.")
    if not is_dir and path.is_dir():
        raise UserError(f"cannot write {path}: it is a directory, and a file is meant.")
    if not is_dir and path.exists() and not stat.S_ISREG(os.stat(path).st_mode):
        raise UserError(f"cannot write {path}: it is a FIFO, socket or device, not a regular file; name a file.")
    if is_dir and path.exists():
        here, target = Path.cwd().resolve(), path.resolve()
        if here == target or target in here.parents:
            raise UserError(f"cannot write directory {path}: it holds the current directory, and an output "
                            "directory is swapped into place whole; name another directory.")


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb") -> Iterator[io.IOBase]:
    """Open a temp file beside `path`; rename it over `path` only if the block succeeds."""
    path = Path(path)
    check_writable(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or ".")
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _swap_in(tmp: Path, path: Path) -> None:
    try:
        os.replace(tmp, path)
    except OSError as exc:  # another run created `path` between our two renames
        raise UserError(f"cannot write directory {path}: another process wrote it at the same time "
                        f"({exc.strerror}); run again.") from None


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_open(path, "wb") as fh:
        fh.write(data)


def write_text(path: str | os.PathLike, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, obj: Any) -> None:
    """Deterministic JSON: sorted keys, fixed indentation, trailing newline."""
    write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serializable: {type(obj).__name__}")


# bounds on untrusted JSON (reports, programs, build records): size, integer digits
# (a 5,000-digit integer is not a byte count) and nesting (deep nesting exhausts recursion)
MAX_JSON_CHARS = 256 << 20
MAX_JSON_INT_DIGITS = 40


def _bounded_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_JSON_INT_DIGITS:
        raise ValueError(f"an integer of {len(text)} digits")
    return int(text)


def json_loads(text: str) -> Any:
    """json.loads with the bounds above; a bound hit is a json.JSONDecodeError like any
    other malformed JSON, so every caller's one-sentence handling covers it."""
    if len(text) > MAX_JSON_CHARS:
        raise json.JSONDecodeError(f"longer than {MAX_JSON_CHARS} characters", "", 0)
    try:
        return json.loads(text, parse_int=_bounded_int)
    except RecursionError:
        raise json.JSONDecodeError("nested too deeply", "", 0) from None
    except ValueError as exc:
        if isinstance(exc, json.JSONDecodeError):
            raise
        raise json.JSONDecodeError(str(exc), "", 0) from None


def write_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> None:
    """Deterministic .npz: fixed member order and timestamps, so equal arrays give equal bytes."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name in sorted(arrays):
            arr = np.asarray(arrays[name])  # not ascontiguousarray: it turns 0-d arrays into 1-d
            member = io.BytesIO()
            np.lib.format.write_array(member, arr, allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            zf.writestr(info, member.getvalue())
    write_bytes(path, buf.getvalue())


# the most an .npz may decompress to (all members): a zip bomb is refused from its directory
MAX_NPZ_BYTES = 2 << 30


def check_npz(path: Path, what: str) -> None:
    """Before reading any array: every member's .npy header parses, declares a plain dtype,
    and declares exactly the bytes the member holds; the members' sizes stay under
    MAX_NPZ_BYTES. UserError naming the file and member otherwise."""
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            total = sum(i.file_size for i in infos)
            if total > MAX_NPZ_BYTES:
                raise UserError(f"{what} file {path} would decompress to {total} bytes (more than "
                                f"{MAX_NPZ_BYTES}): refused before reading.")
            for info in infos:
                with zf.open(info) as fh:
                    version = np.lib.format.read_magic(fh)
                    read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                                   else np.lib.format.read_array_header_2_0)
                    shape, _fortran, dtype = read_header(fh, max_header_size=10000)
                    header = fh.tell()
                if dtype.hasobject:
                    raise UserError(f"{what} file {path}: member {info.filename} holds Python objects, "
                                    "which edgevio does not load.")
                n = 1
                for d in shape:
                    n *= int(d)
                if header + n * dtype.itemsize != info.file_size:
                    raise UserError(f"{what} file {path}: member {info.filename} declares shape {tuple(shape)} "
                                    f"({n * dtype.itemsize} bytes) but holds {info.file_size - header}; the file is "
                                    "damaged.")
    except UserError:
        raise
    except Exception as exc:  # zipfile and numpy raise many kinds for corrupt archives
        raise UserError(f"{what} file {path} is not a readable .npz archive ({exc.__class__.__name__}).") from None


def read_npz(path: str | os.PathLike, what: str = "arrays") -> dict[str, np.ndarray]:
    """Load every array of an .npz file, or raise UserError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{what} file {path} does not exist.")
    check_npz(path, what)
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except MemoryError:
        raise UserError(f"{what} file {path} is too large to load into memory.") from None
    except Exception as exc:  # numpy raises many kinds for corrupt archives
        raise UserError(f"{what} file {path} is not a readable .npz archive ({exc.__class__.__name__}).") from None


class LazyNpyMember:
    """One uncompressed .npz member read slice by slice from disk: memory stays bounded by
    the slice, whatever the file's size (calibration sets can be large)."""

    def __init__(self, path: Path, name: str, offset: int, dtype: np.dtype, shape: tuple[int, ...]):
        self.path, self.name, self.offset, self.dtype, self.shape = path, name, offset, dtype, shape
        self.ndim = len(shape)
        self.row_bytes = int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize if shape else dtype.itemsize

    def __len__(self) -> int:
        return self.shape[0] if self.shape else 1

    def __getitem__(self, key):
        if isinstance(key, (int, np.integer)) and not isinstance(key, (bool, np.bool_)) and self.shape:  # one row, read alone (not a view of the whole array)
            i = int(key) + (self.shape[0] if key < 0 else 0)
            if not 0 <= i < self.shape[0]:
                raise IndexError(f"index {int(key)} is out of bounds for {self.shape[0]} rows")
            return self[i:i + 1][0].copy()
        if not isinstance(key, slice) or key.step not in (None, 1) or not self.shape:
            return self.read()[key]
        start, stop, _ = key.indices(self.shape[0])
        count = max(stop - start, 0)
        with open(self.path, "rb") as fh:
            fh.seek(self.offset + start * self.row_bytes)
            data = np.fromfile(fh, dtype=self.dtype, count=count * (self.row_bytes // self.dtype.itemsize))
        return data.reshape((count,) + tuple(self.shape[1:]))

    def read(self) -> np.ndarray:
        return self[0:len(self)] if self.shape else read_npz(self.path)[self.name]

    def __array__(self, dtype=None, copy=None):
        arr = self.read()
        return arr.astype(dtype) if dtype is not None else arr


def open_npz_lazy(path: str | os.PathLike, what: str = "arrays") -> dict[str, Any]:
    """Like read_npz, but uncompressed C-order members come back as LazyNpyMember."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{what} file {path} does not exist.")
    check_npz(path, what)
    out: dict[str, Any] = {}
    try:
        with zipfile.ZipFile(path) as zf, open(path, "rb") as raw:
            for info in zf.infolist():
                name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                if info.compress_type != zipfile.ZIP_STORED:
                    return read_npz(path, what)
                raw.seek(info.header_offset)
                local = raw.read(30)
                if local[:4] != b"PK\x03\x04":
                    raise ValueError("bad local header")
                name_len, extra_len = int.from_bytes(local[26:28], "little"), int.from_bytes(local[28:30], "little")
                raw.seek(info.header_offset + 30 + name_len + extra_len)
                version = np.lib.format.read_magic(raw)
                read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, fortran, dtype = read_header(raw)
                if fortran or dtype.hasobject:
                    return read_npz(path, what)
                member = LazyNpyMember(path, name, raw.tell(), dtype, tuple(shape))
                if member.offset + len(member) * member.row_bytes > path.stat().st_size:
                    raise UserError(f"{what} file {path}: member {info.filename} declares shape {tuple(shape)}, "
                                    "more bytes than the file holds; the file is damaged.")
                out[name] = member
    except UserError:
        raise
    except Exception as exc:
        raise UserError(f"{what} file {path} is not a readable .npz archive ({exc.__class__.__name__}).") from None
    return out


BUILD_MARKER = "build.json"


def is_edgevio_build(path: str | os.PathLike) -> bool:
    """A directory edgevio compile wrote: its build.json and the Makefile's generated header."""
    path = Path(path)
    try:
        head = (path / "Makefile").read_bytes()[:64]
    except OSError:
        return False
    return (path / BUILD_MARKER).is_file() and head.startswith(b"# Generated by edgevio compile")


def check_replaceable_dir(path: str | os.PathLike) -> None:
    """An output directory is swapped in whole: only an empty one or an edgevio build may be replaced."""
    path = Path(path)
    if path.is_dir() and any(path.iterdir()) and not is_edgevio_build(path):
        raise UserError(f"cannot write directory {path}: it exists, is not empty and is not an edgevio build, "
                        "and an output directory is replaced whole; name a new or empty directory.")


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Build a directory in a temp sibling, then swap it into place (old one removed only then)."""
    path = Path(path)
    check_writable(path, is_dir=True)
    check_replaceable_dir(path)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or "."))
    try:
        yield tmp
        os.chmod(tmp, 0o755)
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent or "."))
            os.rmdir(old)
            try:
                os.replace(path, old)
            except OSError as exc:  # a mount point, a directory in use elsewhere
                raise UserError(f"cannot replace directory {path}: {exc.strerror}.") from None
            try:
                _swap_in(tmp, path)
            except UserError:  # put the old build back, unless a concurrent run's build took its place
                with contextlib.suppress(OSError):
                    os.replace(old, path)
                raise
            finally:
                shutil.rmtree(old, ignore_errors=True)
        else:
            _swap_in(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
