"""The file helpers, for code outside the library: scripts, benchmarks and tests.

Their home is the library's own :mod:`kalmanbc._io` (atomic writes, verified torch files,
directory locks, seeding; its docstring states the guarantees), which every layer of kalmanbc
imports; this module names the same objects publicly, so that nothing outside kalmanbc imports a
private module (``tests/test_private_names.py``).
"""

from __future__ import annotations

from kalmanbc import _io
from kalmanbc._io import *  # noqa: F403  (exactly the names of _io.__all__)

#: the same list as the library's: one home for which helpers are public
__all__ = list(_io.__all__)
