"""JAX's persistent compilation cache for the command line: compile once, load it next time.

Run as a program, the CLI keeps the cache in the user's cache folder (``$XDG_CACHE_HOME/
danceestim/jax``, default ``~/.cache/danceestim/jax``, mode 0700; a folder that others could
write to is refused with a one-line warning), every program stored however small or quick to
compile, so a second run loads what the first compiled. An explicit
``JAX_COMPILATION_CACHE_DIR`` is used instead; ``--no-compile-cache`` turns it off.

Imports: the standard library; JAX only inside :func:`use_compile_cache`.
"""

from __future__ import annotations

import os
import pathlib
import stat
import sys

__all__ = ["CACHE_ENV", "cache_folder", "private_folder", "use_compile_cache"]

CACHE_ENV = "JAX_COMPILATION_CACHE_DIR"
"""The environment variable of JAX's own cache folder setting (it wins over the default folder)."""

def cache_folder() -> pathlib.Path:
    """The default compilation cache: ``<user cache>/danceestim/jax``, where the user cache is
    ``$XDG_CACHE_HOME`` when set to an absolute path (the XDG rule), else ``~/.cache``."""
    base = os.environ.get("XDG_CACHE_HOME", "")
    root = pathlib.Path(base) if os.path.isabs(base) else pathlib.Path.home() / ".cache"
    return root / "danceestim" / "jax"


def private_folder(path: pathlib.Path) -> str | None:
    """Create ``path``, its ``danceestim`` parent and the user cache folder above (mode 0700)
    as needed; None if ``path`` and its parent are folders of this user that nobody else can
    write to, else why not."""
    try:
        path.parent.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        return f"cannot create {path.parent.parent}: {exc.strerror or exc}"
    for folder in (path.parent, path):
        try:
            folder.mkdir(mode=0o700, exist_ok=True)
            st = folder.stat()
        except OSError as exc:
            return f"cannot create {folder}: {exc.strerror or exc}"
        if not stat.S_ISDIR(st.st_mode):
            return f"{folder} is not a folder"
        if st.st_uid != os.getuid():
            return f"{folder} belongs to another user"
        if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
            return f"{folder} can be written by others (mode {stat.S_IMODE(st.st_mode):o})"
    return None


def use_compile_cache(*, enabled: bool = True) -> str | None:
    """Turn JAX's persistent compilation cache on (before the first compile), storing every
    program; returns its folder, or None where it stays off (``enabled`` False, or a default
    folder that is not private: one warning line on stderr)."""
    import jax

    if not enabled:
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    path = os.environ.get(CACHE_ENV)  # the user's choice, read by JAX itself
    if not path:
        folder = cache_folder()
        why = private_folder(folder)
        if why is not None:
            print(f"danceestim: warning: compilation cache off: {why}", file=sys.stderr, flush=True)
            return None
        path = str(folder)
        jax.config.update("jax_compilation_cache_dir", path)
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    if "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES" not in os.environ:
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return path
