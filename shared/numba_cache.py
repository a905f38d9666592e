"""Where numba keeps the machine code of chronofleet's compiled functions (import before numba).

numba caches compiled functions next to their module (``@njit(cache=True)``), so later processes
load them in well under a second instead of compiling for seconds.  A coordinator run by a
service user that may not write the installation has no such place, and without one numba
refuses to compile a cached function at all (``cannot cache function ...: no locator
available``).  So before numba is first imported, :func:`settle` points ``NUMBA_CACHE_DIR`` at a
folder of this user's in the temp directory when the installation is not writable.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def cache_folder_for(module_file: str) -> str | None:
    """A per-user temp folder when ``module_file``'s folder is not writable; None when the default
    place is writable or ``NUMBA_CACHE_DIR`` is set already."""
    if os.environ.get("NUMBA_CACHE_DIR") or os.access(Path(module_file).parent, os.W_OK):
        return None
    return str(Path(tempfile.gettempdir()) / f"chronofleet-numba-{os.getuid()}")


def settle(module_file: str) -> None:
    """Set ``NUMBA_CACHE_DIR`` if ``module_file``'s folder cannot hold numba's cache."""
    folder = cache_folder_for(module_file)
    if folder is not None:
        os.environ["NUMBA_CACHE_DIR"] = folder
