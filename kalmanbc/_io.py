"""Atomic file writing, verified torch files, directory locks and seeding, shared by every layer.

Atomic: every file kalmanbc writes goes through :func:`atomic_write`: the bytes land in a temporary
file ``.NAME.<pid>-<random>.tmp`` in the destination's folder, are flushed and fsynced, then renamed
over the destination. A run killed at any moment leaves either the old file or the new one, never
half of one; the temporary file a killed writer leaves behind is removed by the next save of the
same file (:func:`remove_stale_temporaries`).

Verified: :func:`save_torch` stores a sha256 of the payload (every tensor's dtype, shape and bytes
and every plain value, in order: :func:`payload_sha256`) inside the file; :func:`load_torch`
checks the zip container's CRC-32 of every member, unpickles with ``weights_only=True`` (tensors
and plain data only, never code) and compares the digest. Damage is a ``ValueError`` naming the
file. A file written before digests were stored (no ``payload_sha256`` entry) is loaded with the
CRC check alone.

Locked: :func:`directory_lock` holds an exclusive ``flock`` on ``DIR/.kalmanbc.lock`` (which
records the holder's pid, host, start time and command) for as long as a run writes into ``DIR``;
a second process gets a ``ValueError`` naming the holder. The kernel drops the lock when its
holder dies (even by ``kill -9``), so a lock file left by a dead process is taken over, and said.
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import fcntl
import hashlib
import io
import json
import os
import random
import re
import socket
import stat
import sys
import tempfile
import time
import zipfile
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = [
    "INTEGRITY_KEY",
    "LOCK_NAME",
    "atomic_save",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "check_distinct",
    "check_input_file",
    "check_writable",
    "directory_lock",
    "file_sha256",
    "json_default",
    "load_torch",
    "payload_sha256",
    "read_json",
    "reading",
    "remove_stale_temporaries",
    "resolved",
    "safe_load_error",
    "save_png",
    "save_torch",
    "seed_everything",
]

INTEGRITY_KEY = "payload_sha256"
LOCK_NAME = ".kalmanbc.lock"
# A temporary file of atomic_write: ``.NAME.<pid>-<random>.tmp`` (mkstemp's random part is 8
# characters of [a-z0-9_]); files of the older ``.NAME.<random>.tmp`` form carry no pid.
_TMP_MIDDLE = re.compile(r"(?:(?P<pid>[0-9]+)-)?[a-z0-9_]{8}")
# A pid-less temporary file older than this is a killed writer's: a live one exists only for
# the time it takes to write and fsync bytes that are already in memory.
_STALE_TMP_AGE_S = 600.0


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path``; on clean exit, rename it over ``path``.

    On an exception the temporary file is removed and ``path`` is left as it was.
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"mode must be 'wb' or 'w', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    fd, tmp = tempfile.mkstemp(
        dir=path.parent, prefix=f".{path.name}.{os.getpid()}-", suffix=".tmp"
    )
    try:
        # mkstemp creates the file 0600; give it the mode an ordinary open() would (umask).
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and exc.filename is None:
            exc.filename = str(path)  # a full disk or a file-size limit: say which file
        raise


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    return True


def remove_stale_temporaries(path: str | os.PathLike[str]) -> list[Path]:
    """Remove the temporary files that killed writers of ``path`` left beside it.

    A ``.NAME.<pid>-<random>.tmp`` is stale when its pid is not running (this process's own are
    live: another thread may be writing); an older pid-less ``.NAME.<random>.tmp`` when it is
    more than :data:`_STALE_TMP_AGE_S` old. Returns what was removed.
    """
    path = Path(path)
    prefix, removed = f".{path.name}.", []
    try:
        entries = list(os.scandir(path.parent))
    except OSError:
        return removed
    now = time.time()
    for e in entries:
        if not (e.name.startswith(prefix) and e.name.endswith(".tmp")):
            continue
        m = _TMP_MIDDLE.fullmatch(e.name[len(prefix) : -len(".tmp")])
        if m is None:  # another file's temporary (NAME.bak's, say) or not ours at all
            continue
        try:
            if m["pid"] is not None:
                pid = int(m["pid"])
                stale = pid != os.getpid() and not _pid_alive(pid)
            else:
                stale = now - e.stat().st_mtime > _STALE_TMP_AGE_S
            if stale:
                os.unlink(e.path)
                removed.append(Path(e.path))
        except FileNotFoundError:  # removed meanwhile by another process
            continue
    return removed


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    with atomic_write(path, "wb") as f:
        f.write(data)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    with atomic_write(path, "w") as f:
        f.write(text)


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=json_default) + "\n")


def save_png(fig: Any, path: str | os.PathLike[str], dpi: int = 100) -> None:
    """Write a matplotlib figure as a PNG, atomically (rendered in memory, then replaced)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    atomic_write_bytes(path, buf.getvalue())


def atomic_save(path: str | os.PathLike[str], save: Callable[[IO[bytes]], None]) -> None:
    """Serialise with ``save(buffer)`` (``torch.save``, ``np.savez``...) and write atomically."""
    buf = io.BytesIO()
    save(buf)
    atomic_write_bytes(path, buf.getvalue())


# --------------------------------------------------------------------------- verified torch files
def file_sha256(path: str | os.PathLike[str]) -> str:
    """The sha256 hex digest of a file's bytes, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def payload_sha256(obj: Any) -> str:
    """sha256 over a nested payload of tensors and plain values, in order.

    Each tensor contributes its dtype, shape and raw bytes; dicts their keys and values in
    insertion order (which ``torch.save``/``torch.load`` keep); lists and tuples their length and
    items; str, int, float (``repr``: exact), bool and None their type and value. The digest does
    not depend on how the zip container lays the bytes out, so it checks what was saved.
    """
    h = hashlib.sha256()
    _feed(h, obj)
    return h.hexdigest()


def _feed(h: Any, obj: Any) -> None:
    import torch

    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous().reshape(-1)
        h.update(f"T{t.dtype}{tuple(obj.shape)}:".encode())
        h.update(t.view(torch.uint8).numpy().tobytes())
    elif isinstance(obj, dict):
        h.update(f"D{len(obj)}:".encode())
        for k, v in obj.items():
            _feed(h, k)
            _feed(h, v)
    elif isinstance(obj, (list, tuple)):
        h.update(f"{'L' if isinstance(obj, list) else 'U'}{len(obj)}:".encode())
        for v in obj:
            _feed(h, v)
    elif obj is None or isinstance(obj, (bool, np.bool_)):
        h.update(f"b:{obj};".encode())
    elif isinstance(obj, (int, np.integer)):
        h.update(f"i:{int(obj)};".encode())
    elif isinstance(obj, (float, np.floating)):
        h.update(f"f:{float(obj)!r};".encode())  # repr is exact (round-trips)
    elif isinstance(obj, str):
        h.update(f"s{len(obj)}:{obj};".encode())
    elif isinstance(obj, (torch.dtype, torch.device)):
        h.update(f"{type(obj).__name__}:{obj};".encode())
    else:
        raise TypeError(f"cannot digest an object of type {type(obj).__name__} in a torch file")


def save_torch(path: str | os.PathLike[str], payload: dict[str, Any]) -> None:
    """``torch.save`` a dict atomically, with its :func:`payload_sha256` under
    :data:`INTEGRITY_KEY` (checked by :func:`load_torch`)."""
    import torch

    if INTEGRITY_KEY in payload:
        raise ValueError(f"payload: the key {INTEGRITY_KEY!r} is reserved for the digest")
    blob = {**payload, INTEGRITY_KEY: payload_sha256(payload)}
    atomic_save(path, lambda f: torch.save(blob, f))


def load_torch(path: str | os.PathLike[str], what: str) -> dict[str, Any]:
    """Read a dict written by :func:`save_torch`, verified; ``what`` names the file kind.

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming the file when the
    zip container is truncated or its CRC fails, when the file holds anything but tensors and
    plain data (a pickle that would import code is refused, never run), or when the stored
    sha256 does not match the payload. The digest is removed from the returned dict.
    """
    import torch

    path = check_input_file(path, what)
    with open(path, "rb") as f:  # OSError (permissions...) passes up as it is
        try:
            with zipfile.ZipFile(f) as z:
                bad = z.testzip()
        except Exception as exc:  # zipfile raises several types on a damaged archive
            raise ValueError(
                f"{path}: not a readable {what} file (truncated, damaged or not a torch file: "
                f"{type(exc).__name__}: {exc})"
            ) from None
    if bad is not None:
        raise ValueError(f"{path}: damaged {what} file (CRC-32 mismatch in member {bad!r})")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types on a damaged or foreign file
        raise ValueError(f"{path}: not a readable {what} file: {safe_load_error(exc)}") from None
    if not isinstance(blob, dict):
        raise ValueError(f"{path}: not a {what} file (it holds a {type(blob).__name__})")
    stored = blob.pop(INTEGRITY_KEY, None)
    if stored is not None:
        try:
            actual = payload_sha256(blob)
        except TypeError as exc:
            raise ValueError(f"{path}: not a {what} file ({exc})") from None
        if actual != stored:
            raise ValueError(
                f"{path}: damaged {what} file (the payload's sha256 {actual[:12]}... differs "
                f"from the stored {str(stored)[:12]}...)"
            )
    return blob


def safe_load_error(exc: BaseException) -> str:
    """A loader's error in words that never advise loading unsafely.

    torch's ``weights_only`` errors suggest re-running with ``weights_only=False`` and numpy's
    object-array error suggests ``allow_pickle=True``: both would run whatever code the file
    holds, so they are replaced by what was found.
    """
    text = str(exc)
    m = re.search(r"GLOBAL ([\w.]+)", text)
    if m:
        return (
            f"refused: it holds a pickled Python object ({m.group(1)}), not only tensors and "
            "plain data; loading it could run code, and kalmanbc files never hold one"
        )
    if "weights_only" in text or "Weights only" in text or "Unpickl" in type(exc).__name__:
        return (
            "refused: it holds pickled data other than tensors and plain values, which "
            "kalmanbc files never hold"
        )
    if "allow_pickle" in text:
        return (
            "refused: it holds pickled Python objects (object arrays), which kalmanbc files "
            "never hold; loading them could run code"
        )
    first = text.strip().splitlines()[0] if text.strip() else ""
    return f"{type(exc).__name__}: {first}" if first else type(exc).__name__


# --------------------------------------------------------------------------- directory locks
_HELD: dict[str, list[Any]] = {}  # realpath -> [fd, depth]: re-entrant within one process


def _read_lock_info(path: Path) -> dict[str, Any]:
    try:
        info = json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return {}
    return info if isinstance(info, dict) else {}


@contextlib.contextmanager
def directory_lock(
    directory: str | os.PathLike[str], purpose: str, log: Callable[[str], None] | None = None
) -> Iterator[Path]:
    """Hold an exclusive lock on ``directory`` (created if missing) for the ``with`` block.

    The lock is an ``flock`` on ``directory/.kalmanbc.lock``, which records the holder (pid, host,
    start time, purpose, command). Raises ``ValueError`` naming the holder's pid when another
    process holds it. A lock file whose holder died (the kernel released its lock) is taken over
    and ``log`` (default: a line on stderr) says so. Re-entrant within one process. The lock file
    is removed on exit, and so are the folders the lock created if they are still empty.
    """
    directory = Path(directory)
    created = []  # the folders this lock creates, leaf first: removed again if left empty
    p = directory
    while not p.exists() and p.parent != p:
        created.append(p)
        p = p.parent
    directory.mkdir(parents=True, exist_ok=True)
    key = os.path.realpath(directory)
    if key in _HELD:
        _HELD[key][1] += 1
        try:
            yield directory / LOCK_NAME
        finally:
            _HELD[key][1] -= 1
        return
    path = directory / LOCK_NAME
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            info = _read_lock_info(path)
            raise ValueError(
                f"{directory} is in use by another kalmanbc process (pid {info.get('pid', '?')} "
                f"on {info.get('host', '?')}, {info.get('purpose', 'a run')} since "
                f"{info.get('started', '?')}); wait for it to end or choose another directory"
            ) from None
        except BaseException:
            os.close(fd)
            raise
        # The previous holder unlinks the file before it unlocks: if that happened between our
        # open and our flock, we locked a file nobody else will see; start again.
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        previous = os.read(fd, 1 << 16).decode(errors="replace").strip()
        if previous:
            try:
                old = json.loads(previous)
            except ValueError:
                old = {}
            old = old if isinstance(old, dict) else {}
            (log or (lambda s: print(s, file=sys.stderr)))(
                f"kalmanbc: taking over the stale lock of {directory} left by pid "
                f"{old.get('pid', '?')} on {old.get('host', '?')} ({old.get('purpose', '?')} "
                f"since {old.get('started', '?')}), which is no longer running"
            )
        info = {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "purpose": purpose,
            "command": " ".join(sys.argv),
        }
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        os.fsync(fd)
        _HELD[key] = [fd, 1]
        try:
            yield path
        finally:
            del _HELD[key]
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)
            # A run refused before it wrote anything leaves no empty folder behind.
            for d in created:
                try:
                    d.rmdir()
                except OSError:
                    break
    finally:
        os.close(fd)  # closing releases the flock


def check_writable(path: str | os.PathLike[str], what: str, directory: bool = False) -> Path:
    """Check, before any work, that ``path`` can be written; return it as a ``Path``.

    A file destination must not be a directory and its folder (or the nearest existing ancestor,
    where the folders will be created) must accept a new file; a directory destination must not
    be a file. The check creates and removes a probe file, so it sees read-only file systems and
    permissions as the real write will. Raises ``ValueError`` naming ``what``, the path and why.
    """
    path = Path(path)
    if directory:
        if path.exists() and not path.is_dir():
            raise ValueError(f"{what} {path}: expected a directory, it is a file")
        probe_dir = path
    else:
        if path.is_dir():
            raise ValueError(f"{what} {path}: expected a file name, it is a directory")
        probe_dir = path.parent
    while not probe_dir.exists():
        if probe_dir.parent == probe_dir:
            break
        probe_dir = probe_dir.parent
    if not probe_dir.is_dir():
        raise ValueError(f"{what} {path}: {probe_dir} is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(dir=probe_dir, prefix=".kalmanbc-probe-", suffix=".tmp")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"{what} {path}: cannot write in {probe_dir}: {exc.strerror}") from None
    return path


# --------------------------------------------------------------------------- reading files
def check_input_file(path: str | os.PathLike[str], what: str) -> Path:
    """``path`` as a ``Path`` if it is a readable regular file; otherwise a one-line error naming
    it: ``FileNotFoundError`` (missing), ``ValueError`` (a directory, a symbolic-link loop)."""
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such {what} file") from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise ValueError(f"{path}: a loop of symbolic links, not a {what} file") from None
        raise
    if not stat.S_ISREG(st.st_mode):
        kind = "a directory" if stat.S_ISDIR(st.st_mode) else "not a regular file"
        raise ValueError(f"{path}: expected a {what} file, it is {kind}")
    return path


def resolved(path: str | os.PathLike[str], what: str) -> Path:
    """``Path(path).resolve()``, with a symbolic-link loop a ``ValueError`` naming ``path``
    (Python before 3.13 raises ``RuntimeError`` there)."""
    try:
        return Path(path).resolve()
    except (RuntimeError, OSError) as exc:
        if isinstance(exc, OSError) and exc.errno != errno.ELOOP:
            raise
        raise ValueError(f"{path}: a loop of symbolic links, not a {what}") from None


_JSON_TYPES = {dict: "object", list: "array", str: "string", int: "number", float: "number",
               bool: "boolean", type(None): "null"}  # fmt: skip


def _json_type_name(t: type) -> str:
    return _JSON_TYPES.get(t, t.__name__)


def read_json(
    path: str | os.PathLike[str], expected_type: type | tuple[type, ...], what: str
) -> Any:
    """The JSON value in ``path``, checked to be of ``expected_type`` (``dict``: a JSON object).

    Every fault of the file is a ``ValueError`` that names it and ``what`` it should be: empty,
    not UTF-8 text (a binary file), not valid JSON, or JSON of another type (``[]`` where an
    object belongs). A missing file is a ``FileNotFoundError`` naming it.
    """
    path = check_input_file(path, what)
    data = path.read_bytes()
    if not data.strip():
        raise ValueError(f"{path}: not a {what} (the file is empty)")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a {what} (not UTF-8 text: a binary file?)") from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not a {what} (not valid JSON: {exc})") from None
    types = expected_type if isinstance(expected_type, tuple) else (expected_type,)
    if not isinstance(obj, types) or (bool not in types and isinstance(obj, bool)):
        want = " or ".join(dict.fromkeys(_json_type_name(t) for t in types))
        got = _json_type_name(type(obj))
        raise ValueError(f"{path}: not a {what} (expected a JSON {want}, got a JSON {got})")
    return obj


@contextlib.contextmanager
def reading(path: str | os.PathLike[str], what: str) -> Iterator[None]:
    """Interpret the contents of ``path`` inside the block: any error there (a missing key, a
    value of the wrong type, a malformed array) is a fault of the file, re-raised as a
    ``ValueError`` that names it. ``OSError`` (the file system's faults) passes unchanged, and so
    does a ``ValueError`` that already names the file."""
    try:
        yield
    except OSError:
        raise
    except Exception as exc:
        text = " ".join(str(exc).split())
        if isinstance(exc, ValueError) and str(path) in text:
            raise
        if isinstance(exc, KeyError):
            text = f"no {exc}"
        elif not isinstance(exc, ValueError):
            text = f"{type(exc).__name__}: {text}" if text else type(exc).__name__
        raise ValueError(f"{path}: not a valid {what} ({text})") from exc


def check_distinct(
    destinations: Mapping[str, str | os.PathLike[str] | None],
    inputs: Mapping[str, str | os.PathLike[str] | None],
) -> None:
    """Refuse, before any work, a destination that is a file the command reads, or another
    destination: ``destinations`` and ``inputs`` map what each path is (``--out``, ``the
    dataset``) to it (None: not given). The same file is found through symbolic links, ``..``
    and hard links (``os.path.samefile``: device and inode); for a path that does not exist yet,
    through its resolved name. Raises ``ValueError`` naming both."""
    dests = [(k, Path(v)) for k, v in destinations.items() if v is not None]
    ins = [(k, Path(v)) for k, v in inputs.items() if v is not None]
    for i, (name, dest) in enumerate(dests):
        for other, src in ins:
            if _same_file(dest, src):
                raise ValueError(
                    f"{name} {dest} is {other} ({src}): writing it would destroy what the command "
                    "reads; choose another destination"
                )
        for other, dest2 in dests[i + 1 :]:
            if _same_file(dest, dest2):
                raise ValueError(f"{name} {dest} and {other} {dest2} are the same file")


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist (yet): compare the names it resolves to
        return os.path.realpath(a) == os.path.realpath(b)


def json_default(o: Any) -> Any:
    """``json.dumps``' ``default`` for kalmanbc's files: numpy scalars and arrays as Python
    numbers and lists, paths as strings; a TypeError for anything else."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"object of type {type(o).__name__} is not JSON serialisable")


def seed_everything(seed: int) -> None:
    """Seed Python's, numpy's and torch's global generators (for code that uses them)."""
    import torch

    if not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
