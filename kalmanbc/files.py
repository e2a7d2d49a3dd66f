"""The file helpers, for code outside the library: scripts, benchmarks and tests.

Their home is the library's own :mod:`kalmanbc._io` (atomic writes, verified torch files,
directory locks, seeding; its docstring states the guarantees), which every layer of kalmanbc
imports; this module names the same objects publicly, so that nothing outside kalmanbc imports a
private module (``tests/test_private_names.py``).
"""

from __future__ import annotations

from kalmanbc._io import (
    INTEGRITY_KEY,
    LOCK_NAME,
    atomic_save,
    atomic_write,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    check_distinct,
    check_input_file,
    check_writable,
    directory_lock,
    file_sha256,
    json_default,
    load_torch,
    payload_sha256,
    read_json,
    reading,
    remove_stale_temporaries,
    resolved,
    safe_load_error,
    save_png,
    save_torch,
    seed_everything,
)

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
