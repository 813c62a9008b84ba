"""One headless OpenGL context per process, created lazily and torn down before ``fork``.

Why the teardown: Mesa's llvmpipe keeps rasteriser threads in the EGL display.
A forked child inherits the display without those threads, so any context it
makes (even a new one) waits forever on the first draw. DataLoader workers are
forked on Linux, so before every fork we release our GL objects and
``eglTerminate`` the display; both parent and child then start a fresh context
on their next render (tens of milliseconds).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, Callable

logger = logging.getLogger(__name__)

_lock = threading.RLock()
_state: "GLState | None" = None
_logged_renderer = False
_fork_hook_installed = False


class GLUnavailableError(RuntimeError):
    """No headless OpenGL (EGL) context could be created; the message says what to install."""


class GLState:
    """The per-process GL context and everything created in it (programs, buffers, caches).

    Attributes:
        ctx: the ``moderngl.Context``.
        pid: the process that created it.
        renderer: the ``GL_RENDERER`` string (``'llvmpipe ...'`` means software).
        caches: per-feature dictionaries (programs, mesh buffers, framebuffers);
            released with the context.
    """

    def __init__(self, ctx: Any, display: int | None) -> None:
        self.ctx = ctx
        self.display = display
        self.pid = os.getpid()
        self.renderer = str(ctx.info.get("GL_RENDERER", "unknown"))
        self.caches: dict[str, dict] = {}

    def cache(self, name: str) -> dict:
        return self.caches.setdefault(name, {})

    def get_or_create(self, cache: str, key: Any, make: Callable[[], Any]) -> Any:
        c = self.cache(cache)
        if key not in c:
            c[key] = make()
        return c[key]


def _egl_library() -> Any | None:
    name = ctypes.util.find_library("EGL")
    if not name:
        return None
    try:
        lib = ctypes.CDLL(name)
    except OSError:
        return None
    lib.eglGetCurrentDisplay.restype = ctypes.c_void_p
    lib.eglTerminate.argtypes = [ctypes.c_void_p]
    lib.eglMakeCurrent.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    return lib


def _release_objects(obj: Any) -> None:
    if isinstance(obj, dict):
        for v in obj.values():
            _release_objects(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            _release_objects(v)
    elif hasattr(obj, "release") and hasattr(obj, "mglo"):
        try:
            obj.release()
        except Exception:  # already released or context gone
            pass
    elif hasattr(obj, "gl_objects"):
        _release_objects(obj.gl_objects())


def release_context() -> None:
    """Release this process's GL context and terminate its EGL display (safe to call any time)."""
    global _state
    with _lock:
        st, _state = _state, None
        if st is None or st.pid != os.getpid():
            return
        try:
            with st.ctx:
                _release_objects(st.caches)
        except Exception:
            pass
        try:
            st.ctx.release()
        except Exception:
            pass
        lib = _egl_library()
        if lib is not None and st.display:
            lib.eglTerminate(ctypes.c_void_p(st.display))
            lib.eglReleaseThread()


def _install_fork_hook() -> None:
    global _fork_hook_installed
    if not _fork_hook_installed and hasattr(os, "register_at_fork"):
        os.register_at_fork(before=release_context)
        _fork_hook_installed = True


def get_gl_state() -> GLState:
    """The GL state of this process, creating the EGL context on first use.

    Use it inside :func:`gl_session` (which makes the context current on the
    calling thread); the context is left current on no thread in between, so any
    thread may render.

    Raises:
        GLUnavailableError: EGL/OpenGL 3.3 is not available (missing system packages).
    """
    global _state, _logged_renderer
    with _lock:
        if _state is not None and _state.pid != os.getpid():
            # Inherited from a parent that forked without our hook: unusable, never touch it.
            _state = None
        if _state is None:
            _install_fork_hook()
            try:
                import moderngl

                ctx = moderngl.create_context(standalone=True, backend="egl", require=330)
            except Exception as exc:
                raise GLUnavailableError(
                    "could not create a headless OpenGL 3.3 context through EGL "
                    f"({type(exc).__name__}: {exc}); install the Debian packages libegl1 libgl1 "
                    "libegl-mesa0 libgl1-mesa-dri (or the NVIDIA EGL driver), or use backend='torch'"
                ) from exc
            lib = _egl_library()
            display = lib.eglGetCurrentDisplay() if lib is not None else None
            _state = GLState(ctx, display)
            if lib is not None and display:
                # Creation left it current on this thread; release it so sessions on any thread can take it.
                lib.eglMakeCurrent(ctypes.c_void_p(display), None, None, None)
            if not _logged_renderer:
                logger.info("kspecpose.render: OpenGL renderer %r (%s)", _state.renderer, ctx.info.get("GL_VERSION"))
                _logged_renderer = True
            else:
                logger.debug("kspecpose.render: recreated the GL context (renderer %r)", _state.renderer)
        return _state


def gl_available() -> bool:
    """Whether a headless OpenGL 3.3 context can be made in this process (creates it on first call)."""
    try:
        get_gl_state()
    except GLUnavailableError:
        return False
    return True


@contextmanager
def gl_session() -> Iterator[GLState]:
    """Hold the process's GL lock with the context current on this thread (re-entrant)."""
    with _lock:
        st = get_gl_state()
        with st.ctx:
            yield st
