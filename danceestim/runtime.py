"""Process set-up for scripts, notebooks and the CLI: :func:`setup`, one call, before JAX starts.

``import danceestim`` changes no global state. A process that wants the engine at full speed
calls :func:`setup` (also ``danceestim.setup``) first thing, before anything runs JAX: XLA reads
its flags when the backend starts, so they cannot change afterwards. It sets

* ``--xla_force_host_platform_device_count=<n>``: one host device per CPU core (at most
  :data:`MAX_HOST_DEVICES`), so the fit, the scoring and the simulator split their batches over
  the cores (:mod:`danceestim.parallel`); a plain process has one host device and runs them on
  one core's worth of XLA's threads;
* ``--xla_cpu_enable_concurrency_optimized_scheduler=false``: a precaution against a deadlock
  (all threads idle in futex) seen with jax 0.10 on small CPU machines when EM is vmapped
  over many models;
* JAX's persistent compilation cache in the user's cache folder (:func:`cache_folder`, mode
  0700; an explicit ``JAX_COMPILATION_CACHE_DIR`` wins; a folder others could write to is
  refused), every program stored however quick to compile, so a new process loads what an
  earlier one compiled.

A flag the user already put in ``XLA_FLAGS`` is never overridden. :func:`backends_started`
tells whether it is too late for flags (and for ``jax.distributed.initialize``).

Imports: the standard library; JAX only inside the functions that configure it.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import stat
import sys
import warnings

__all__ = ["CACHE_ENV", "MAX_HOST_DEVICES", "Setup", "backends_started", "cache_folder", "configure_xla",
           "default_host_devices", "private_folder", "setup", "use_compile_cache"]

MAX_HOST_DEVICES = 8
"""The most host devices ``setup(host_devices="auto")`` asks for (one per CPU core up to this)."""

CACHE_ENV = "JAX_COMPILATION_CACHE_DIR"
"""The environment variable of JAX's own cache folder setting (it wins over the default folder)."""

_SCHEDULER = "--xla_cpu_enable_concurrency_optimized_scheduler=false"


def configure_xla(host_devices: int | None = None) -> str:
    """Add the project's XLA flags to ``XLA_FLAGS`` (unless set); returns the resulting value.

    Args:
        host_devices: number of host (CPU) devices; ``None`` leaves the device count alone.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    extra = []
    if "xla_cpu_enable_concurrency_optimized_scheduler" not in flags:
        extra.append(_SCHEDULER)
    if host_devices is not None and "xla_force_host_platform_device_count" not in flags:
        extra.append(f"--xla_force_host_platform_device_count={int(host_devices)}")
    if extra:
        if backends_started():
            warnings.warn("configure_xla called after JAX started: the new XLA flags take effect in new processes only",
                          RuntimeWarning, stacklevel=2)
        os.environ["XLA_FLAGS"] = " ".join([flags] + extra).strip()
    return os.environ.get("XLA_FLAGS", "")


def backends_started() -> bool | None:
    """Whether JAX has started its backends in this process (after which XLA flags, the CPU
    device count and ``jax.distributed.initialize`` no longer take effect); ``None``: this JAX
    version gives no way to tell.

    JAX has no public API for this question (``jax.extend.backend.backends()`` answers it by
    starting them), so this is the one place that reads a private name:
    ``jax._src.xla_bridge.backends_are_initialized``, the check ``jax.distributed.initialize``
    makes itself (checked with jax and jaxlib 0.10.2). Without ``jax`` imported nothing has
    started, and ``jax`` is not imported here.
    """
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        check = xla_bridge.backends_are_initialized
    except (ImportError, AttributeError):
        return None
    return bool(check())


def default_host_devices() -> int:
    """One host device per CPU core this process may run on (its affinity mask where the
    platform has one), at most :data:`MAX_HOST_DEVICES`."""
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_HOST_DEVICES))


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
    """Turn JAX's persistent compilation cache on, storing every program; returns its folder,
    or None where it stays off (``enabled`` False, or a default folder that is not private: a
    ``RuntimeWarning`` says why). Takes effect from the next compile, also after JAX started."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    if not enabled:
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    path = os.environ.get(CACHE_ENV)  # the user's choice, read by JAX itself
    if not path:
        folder = cache_folder()
        why = private_folder(folder)
        if why is not None:
            warnings.warn(f"compilation cache off: {why}", RuntimeWarning, stacklevel=2)
            return None
        path = str(folder)
        jax.config.update("jax_compilation_cache_dir", path)
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    if "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES" not in os.environ:
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    if backends_started():
        # JAX decides once, at its first compile, whether a cache is in use; start it afresh
        # so the folder set now serves the next compile.
        compilation_cache.reset_cache()
    return path


@dataclasses.dataclass(frozen=True)
class Setup:
    """What :func:`setup` set.

    Attributes:
        host_devices: the host device count asked for (None: left as it was).
        xla_flags: ``XLA_FLAGS`` after the call (new processes started from here inherit it).
        compile_cache: the persistent compilation cache folder, or None where it is off.
        flags_in_effect: False when JAX had started before the call: the XLA flags then apply
            to new processes only (restart, and call :func:`setup` first).
    """

    host_devices: int | None
    xla_flags: str
    compile_cache: str | None
    flags_in_effect: bool


def setup(*, host_devices: int | str | None = "auto", compile_cache: bool = True) -> Setup:
    """Set this process up for danceestim: host devices, the scheduler flag, the compilation
    cache. Call it first, before anything runs JAX (the first line of a script, the first cell
    of a notebook); calling it again is harmless.

    Args:
        host_devices: ``"auto"`` (one per CPU core, at most :data:`MAX_HOST_DEVICES`), a count
            >= 1, or None to leave the device count alone. A count the user already gave in
            ``XLA_FLAGS`` wins.
        compile_cache: keep compiled programs in the user's cache folder (see
            :func:`use_compile_cache`); False turns JAX's persistent cache off.

    Returns:
        :class:`Setup`, what was set. After JAX started, the flags cannot take effect in this
        process: a ``RuntimeWarning`` says so and what to do, and ``flags_in_effect`` is False
        (the cache is still turned on).
    """
    if host_devices == "auto":
        count = default_host_devices()
    elif host_devices is None:
        count = None
    elif isinstance(host_devices, bool) or not isinstance(host_devices, int) or host_devices < 1:
        raise ValueError(f"host_devices must be 'auto', None or a count >= 1, got {host_devices!r}")
    else:
        count = host_devices
    if not isinstance(compile_cache, bool):
        raise TypeError(f"compile_cache must be True or False, got {compile_cache!r}")
    before = os.environ.get("XLA_FLAGS", "")
    started = bool(backends_started())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # configure_xla's own note; said below
        flags = configure_xla(host_devices=count)
    late = started and flags != before
    if late:
        warnings.warn("danceestim.setup(): JAX has already started in this process, so the XLA flags it sets "
                      "(host devices, scheduler) apply to new processes only. Call danceestim.setup() before "
                      "anything runs JAX: first thing in a script, or in the first cell of a notebook "
                      "(restart the kernel).", RuntimeWarning, stacklevel=2)
    return Setup(host_devices=count, xla_flags=flags, compile_cache=use_compile_cache(enabled=compile_cache),
                 flags_in_effect=not late)
