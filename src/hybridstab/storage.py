"""Run-folder files: atomic writes, validated reads and an exclusive folder lock.

Every file the tool reads back passes through :func:`read_json` (UTF-8, JSON, a JSON
Schema with a ``finite`` keyword for numbers that must not be NaN or ±Infinity) or
:func:`read_npz` (no pickles; each array's dtype kind, shape and finiteness), so a damaged
or foreign file is reported as one line ``FILE: FIELD: expected …, got …`` before any
number in it is used. Writers replace files atomically (:func:`atomic_write`), and a
command that writes into a folder holds :class:`FolderLock` on it for its whole run.

This module imports nothing else of the package: every layer may use it.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import threading
import uuid
import zipfile
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import jsonschema
import numpy as np

LOCK_NAME = ".lock"


class FileFormatError(ValueError):
    """A file is missing, unreadable or not what its format says (one line: file, field,
    what was expected)."""


class FolderError(OSError):
    """A run folder cannot be written or is in use by another command (one line)."""


class Interrupted(BaseException):
    """SIGINT: not a KeyboardInterrupt, which click would turn into a plain abort."""


#: Set by the command line's SIGINT handler. The exception the handler raises can be
#: swallowed on its way up (IPOPT's callbacks turn it into a failed solve; CasADi and
#: SciPy calls may drop it), so no file is committed once it is set: an interrupted command
#: leaves the folder as it was, whatever the code it interrupted made of the exception.
INTERRUPT = threading.Event()


# -- writing ----------------------------------------------------------------------------------
def atomic_write(path: Path, write: Callable[[str], object]) -> None:
    """Call ``write(tmp_name)`` and move the file into ``path`` in one step (no torn files);
    raises :class:`Interrupted` instead of moving it once :data:`INTERRUPT` is set."""
    path = Path(path)
    # The temporary keeps the suffix: writers such as Pillow pick the format from it.
    name = str(path.parent / f".{path.stem}.{os.getpid()}.{uuid.uuid4().hex}.tmp{path.suffix}")
    # Mode 0o666 under the umask, as a plain open() would (mkstemp's would be 0600).
    os.close(os.open(name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    try:
        write(name)
        if INTERRUPT.is_set():
            raise Interrupted
        os.replace(name, path)
    finally:
        if os.path.exists(name):
            os.unlink(name)


def write_text(path: Path, text: str) -> None:
    """``path`` replaced atomically by ``text`` (UTF-8)."""
    atomic_write(path, lambda name: Path(name).write_text(text, encoding="utf-8"))


def write_json(path: Path, data: object) -> None:
    """``path`` replaced atomically by ``data`` as indented JSON."""
    write_text(path, json.dumps(data, indent=2) + "\n")


def write_results(folder: Path, stem: str, meta: dict, arrays: Mapping[str, np.ndarray]) -> None:
    """``folder/stem.npz`` (the arrays) and ``folder/stem.json`` (meta with the NPZ's
    SHA-256 as ``npz_sha256``), each atomically; the JSON last, so a reader that finds it
    finds its arrays, and :func:`check_pair` tells a JSON from another run's NPZ."""

    def write_npz(name: str) -> None:
        with open(name, "wb") as fh:
            np.savez(fh, allow_pickle=True, **arrays)  # numpy's default, named for mypy
        meta["npz_sha256"] = sha256_file(Path(name))

    atomic_write(Path(folder) / f"{stem}.npz", write_npz)
    write_json(Path(folder) / f"{stem}.json", meta)


def check_pair(json_path: Path, meta: Mapping, npz_path: Path) -> None:
    """Raise :class:`FileFormatError` when ``meta`` records an ``npz_sha256`` that is not
    ``npz_path``'s (the two files come from different runs, or one was replaced)."""
    recorded = meta.get("npz_sha256")
    if recorded is not None and recorded != sha256_file(npz_path):
        raise FileFormatError(
            f"{npz_path}: npz_sha256: not the arrays {json_path.name} was written with "
            "(the pair comes from different runs; run the stage again)"
        )


def sha256_file(path: Path) -> str:
    """SHA-256 of a file's bytes (hex), or ``"absent"`` when there is no such file."""
    path = Path(path)
    if not path.is_file():
        return "absent"
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


# -- folders --------------------------------------------------------------------------------
def ensure_writable(folder: Path) -> Path:
    """Create ``folder`` (and its parents) if needed and check that a file can be created
    in it, before any work whose result would be lost; raises :class:`FolderError`."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write-test.{os.getpid()}.{uuid.uuid4().hex}"
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        probe.unlink()
    except FileExistsError:
        raise FolderError(f"{folder}: exists and is not a folder") from None
    except OSError as exc:
        raise FolderError(f"{folder}: cannot write there ({exc.strerror or exc})") from None
    return folder


def _open_lock(path: Path, *modes: int) -> int | None:
    """The lock file opened in the first of ``modes`` that the folder allows; with more
    than one mode (a reader's), None where none does because the folder is read-only."""
    for mode in modes:
        try:
            return os.open(path, mode | os.O_NOFOLLOW, 0o666)
        except OSError as exc:
            last = exc
            if exc.errno not in (errno.EACCES, errno.EROFS, errno.EPERM, errno.ENOENT):
                break
    else:
        if len(modes) > 1:
            return None
    raise FolderError(f"{path}: cannot open the lock file ({last.strerror or last})") from None


class FolderLock:
    """A ``flock`` on ``folder/.lock`` for one command's whole run: exclusive for a command
    that writes the folder, ``shared`` for one that only reads it (a study writing its
    results elsewhere), which other readers share and every writer excludes.

    A second command that cannot have the lock fails at once with the holder's PID and
    command (a reader names itself only where it can write the lock file) instead of
    interleaving its files with the first's. A reader neither probes nor needs a writable
    folder: in a read-only one without a lock file no writer can run, and it goes unlocked.
    The lock is released when the process ends, however it ends; the file itself stays
    (removing it would race)."""

    def __init__(self, folder: Path, command: str, shared: bool = False) -> None:
        self.folder = Path(folder)
        self.command = command
        self.shared = shared
        self._fd: int | None = None

    def __enter__(self) -> FolderLock:
        path = self.folder / LOCK_NAME
        if not self.shared:
            ensure_writable(self.folder)
        elif not self.folder.is_dir():
            raise FolderError(f"{self.folder}: no such folder")
        modes = (os.O_RDWR | os.O_CREAT, os.O_RDONLY) if self.shared else (os.O_RDWR | os.O_CREAT,)
        opened = _open_lock(path, *modes)
        if opened is None:  # a reader in a read-only folder: no writer can run there
            return self
        fd = opened
        try:
            fcntl.flock(fd, (fcntl.LOCK_SH if self.shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except OSError as exc:
            holder = os.pread(fd, 200, 0).decode("utf-8", "replace").strip() or "unknown"
            os.close(fd)
            if exc.errno in (errno.EAGAIN, errno.EACCES):
                raise FolderError(
                    f"{self.folder}: in use by another hybridstab command (PID {holder}); "
                    "wait for it to finish or use another folder"
                ) from None
            raise FolderError(f"{path}: cannot lock ({exc.strerror or exc})") from None
        if fcntl.fcntl(fd, fcntl.F_GETFL) & os.O_ACCMODE == os.O_RDWR:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()} {self.command}\n".encode(), 0)
        self._fd = fd
        return self

    def __exit__(self, *exc: object) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor releases the flock
            self._fd = None


# -- reading JSON -------------------------------------------------------------------------
def _finite(  # noqa: ARG001 — jsonschema's signature
    validator: object, wanted: bool, instance: object, schema: object
) -> Iterator[jsonschema.ValidationError]:
    if wanted and isinstance(instance, float) and not np.isfinite(instance):
        yield jsonschema.ValidationError("expected a finite number", validator="finite")


_Validator = jsonschema.validators.extend(jsonschema.Draft202012Validator, {"finite": _finite})

_JSON_TYPES = {
    "object": "an object",
    "array": "a list",
    "string": "a string",
    "number": "a number",
    "integer": "an integer",
    "boolean": "true or false",
    "null": "null",
}


def _describe(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return repr(value if len(value) <= 40 else value[:37] + "...")
    return "a list" if isinstance(value, list) else "an object"


def _field(path: Iterable[str | int]) -> str:
    text = ""
    for part in path:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else str(part))
    return text or "(top level)"


def _message(error: jsonschema.ValidationError) -> str:
    """One line for a schema violation: ``FIELD: expected …, got …``."""
    where, kind, want = list(error.absolute_path), error.validator, error.validator_value
    got = _describe(error.instance)
    if kind == "required":
        missing = next(k for k in want if k not in error.instance)
        return f"{_field([*where, missing])}: missing"
    if kind == "type":
        types = [want] if isinstance(want, str) else list(want)
        return f"{_field(where)}: expected {' or '.join(_JSON_TYPES[t] for t in types)}, got {got}"
    if kind == "const":
        return f"{_field(where)}: expected {want!r}, got {got}"
    if kind == "enum":
        return f"{_field(where)}: expected one of {', '.join(map(repr, want))}, got {got}"
    if kind in ("minItems", "maxItems"):
        n = len(error.instance)
        bound = "at least" if kind == "minItems" else "at most"
        if error.schema.get("minItems") == error.schema.get("maxItems"):
            bound = "exactly"
        return f"{_field(where)}: expected {bound} {want} entries, got {n}"
    if kind in ("minimum", "exclusiveMinimum", "maximum", "exclusiveMaximum"):
        op = {"minimum": "≥", "exclusiveMinimum": ">", "maximum": "≤", "exclusiveMaximum": "<"}
        return f"{_field(where)}: expected a number {op[kind]} {want}, got {got}"
    if kind == "minLength":
        return f"{_field(where)}: expected a non-empty string"
    if kind == "additionalProperties":
        return f"{_field(where)}: {error.message}"
    if kind == "finite":
        return f"{_field(where)}: expected a finite number, got {got}"
    return f"{_field(where)}: {error.message}"


def parse_json_text(path: Path, raw: bytes, schema: Mapping | None = None) -> dict:
    """``raw`` (the bytes of ``path``) as a JSON object valid under ``schema``."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FileFormatError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise FileFormatError(
            f"{path}: not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})"
        ) from None
    except RecursionError:
        raise FileFormatError(f"{path}: not valid JSON (nested too deeply)") from None
    if not isinstance(data, dict):
        raise FileFormatError(f"{path}: (top level): expected an object, got {_describe(data)}")
    if schema is not None:
        # The format first: a file of another kind is named as such, not by its first field.
        fmt = schema.get("properties", {}).get("format")
        if fmt is not None and "const" in fmt and data.get("format") != fmt["const"]:
            got = _describe(data["format"]) if "format" in data else "no format"
            raise FileFormatError(f"{path}: format: expected {fmt['const']!r}, got {got}")
        error = jsonschema.exceptions.best_match(_Validator(schema).iter_errors(data))
        if error is not None:
            raise FileFormatError(f"{path}: {_message(error)}")
    return data


def read_json(path: Path, schema: Mapping | None = None) -> dict:
    """The JSON object in ``path``, checked against ``schema`` (a JSON Schema dict; the
    extra keyword ``"finite": true`` rejects NaN and ±Infinity); raises
    :class:`FileFormatError` naming the file and the first offending field."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise FileFormatError(f"{path}: no such file") from None
    except OSError as exc:
        raise FileFormatError(f"{path}: cannot read ({exc.strerror or exc})") from None
    return parse_json_text(path, raw, schema)


# Schema building blocks shared by the formats.
NUMBER = {"type": "number", "finite": True}
ANY_NUMBER = {"type": "number"}  # a figure that may legitimately be ±Infinity (a failed trial)
POSITIVE = {"type": "number", "finite": True, "exclusiveMinimum": 0}
NONNEG = {"type": "number", "finite": True, "minimum": 0}
INTEGER = {"type": "integer", "minimum": 0}
STRING = {"type": "string"}
BOOLEAN = {"type": "boolean"}


def numbers(length: int | None = None) -> dict:
    """A list of finite numbers (of exactly ``length`` entries when given)."""
    schema: dict = {"type": "array", "items": NUMBER}
    if length is not None:
        schema |= {"minItems": length, "maxItems": length}
    return schema


def obj(required: Mapping[str, Mapping], optional: Mapping[str, Mapping] | None = None) -> dict:
    """An object with the ``required`` and ``optional`` properties (others allowed)."""
    props = dict(required) | dict(optional or {})
    return {"type": "object", "required": list(required), "properties": props}


def nullable(schema: Mapping) -> dict:
    return {"anyOf": [{"type": "null"}, dict(schema)]}


# -- reading NPZ ----------------------------------------------------------------------------
@dataclass(frozen=True)
class ArraySpec:
    """What one array of an NPZ file must be: dtype kind (``"f"`` float, ``"i"`` integer,
    ``"fi"`` either), shape (ints are exact, strings name a dimension that must agree
    across the file's arrays and with the caller's ``dims``, None is free) and whether
    every entry must be finite."""

    shape: tuple[int | str | None, ...]
    kind: str = "f"
    finite: bool = True


def read_npz(
    path: Path,
    specs: Mapping[str, ArraySpec],
    dims: Mapping[str, int] | None = None,
    optional: tuple[str, ...] = (),
) -> dict[str, np.ndarray]:
    """The arrays of ``path`` (``allow_pickle=False``: no code runs), each checked against
    ``specs``; arrays named in ``optional`` may be absent, others not in ``specs`` are
    returned unchecked. Raises :class:`FileFormatError` naming the file and array."""
    path = Path(path)
    if not path.is_file():
        raise FileFormatError(f"{path}: no such file")
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise FileFormatError(f"{path}: expected an NPZ archive, got a single array")
        with data:
            arrays = {k: data[k] for k in data.files}
    except FileFormatError:
        raise
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise FileFormatError(
            f"{path}: not a readable NPZ file without pickles ({reason})"
        ) from None
    known = dict(dims or {})
    for name, spec in specs.items():
        if name not in arrays:
            if name in optional:
                continue
            raise FileFormatError(f"{path}: {name}: missing array")
        a = arrays[name]
        if a.dtype.kind not in spec.kind:
            want = {"f": "floating-point", "i": "integer"}.get(spec.kind, "numeric")
            raise FileFormatError(f"{path}: {name}: expected {want} values, got dtype {a.dtype}")
        if len(a.shape) != len(spec.shape) or any(
            isinstance(s, int) and s != n for s, n in zip(spec.shape, a.shape, strict=False)
        ):
            raise FileFormatError(
                f"{path}: {name}: expected shape {_shape(spec.shape, known)}, got {a.shape}"
            )
        for s, n in zip(spec.shape, a.shape, strict=True):
            if isinstance(s, str) and known.setdefault(s, n) != n:
                raise FileFormatError(
                    f"{path}: {name}: expected shape {_shape(spec.shape, known)} "
                    f"({s} = {known[s]}), got {a.shape}"
                )
        if spec.finite and a.dtype.kind == "f" and not np.isfinite(a).all():
            bad = int(np.size(a) - np.isfinite(a).sum())
            raise FileFormatError(f"{path}: {name}: expected finite values, got {bad} non-finite")
    return arrays


def _shape(shape: tuple, known: Mapping[str, int]) -> str:
    parts = [str(known.get(s, s)) if isinstance(s, str) else ("*" if s is None else str(s))
             for s in shape]  # fmt: skip
    return "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"
