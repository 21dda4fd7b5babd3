"""The process's one offscreen OpenGL context, shared by every GL render in lego.

:func:`gl_context` returns the shared :class:`OffscreenGL`. It owns the single
``pyrender.OffscreenRenderer`` (created on first use, resized per call), the
lock that serialises its use across threads, detaching the context from a
thread after each render, remembering a failure so it is paid once, fork
safety, and freeing the context at exit. Anything that renders with pyrender
(the viz backend, tests comparing against pyrender, benchmarks) should go
through it rather than make its own renderer:

    with gl_context().current(256) as r:   # lock held, renderer at 256 x 256 px
        color, depth = r.render(scene)

Headless machines get EGL because ``lego/__init__`` sets ``PYOPENGL_PLATFORM``
before pyrender is imported; where no context can be made at all,
:meth:`OffscreenGL.available` says so and lego.viz falls back to matplotlib.
pyrender is imported lazily so ``import lego.viz`` stays cheap.
"""

from __future__ import annotations

import atexit
import os
import threading
from contextlib import contextmanager
from typing import TYPE_CHECKING, Iterator

if TYPE_CHECKING:  # pragma: no cover
    import pyrender

__all__ = ["OffscreenGL", "gl_context", "gl_available"]


def _import_torch_compiler_first() -> None:
    """Import torch's compiler stack before the first GL context exists.

    With a torch build that ships triton, importing triton after a Mesa GL
    context was created segfaults the process, and ``torch.optim`` imports it
    lazily on its first step. Importing it here, before the context, is safe.
    """
    try:
        import torch._dynamo  # noqa: F401
    except Exception:  # a torch without the compiler stack has nothing to protect
        pass


class OffscreenGL:
    """One lazily created offscreen GL context (a ``pyrender.OffscreenRenderer``).

    Use the shared instance from :func:`gl_context`; a second instance that also
    creates a renderer would share the EGL display with the first, and deleting
    either calls ``eglTerminate``, which kills the other's context.

    Thread safety: a GL context may be current in one thread at a time, so every
    use of the renderer must hold :attr:`lock` (a re-entrant ``threading.RLock``)
    from :meth:`renderer` until after :meth:`release`. :meth:`current` does all
    three and is the usual way in. Creation, resizing, :meth:`disable` and
    :meth:`close` take the lock themselves.

    Failures are remembered: once creating the context (or, through
    :meth:`disable`, a draw) has failed, :meth:`available` is False and
    :meth:`renderer` raises ``RuntimeError`` for the rest of the process,
    without trying again.

    Fork: GL state does not survive ``fork()``. A child of a process that already
    made a context must not use or free the parent's, and creating a fresh one
    there hangs with Mesa llvmpipe (its worker threads are gone), so in such a
    child the context reports unavailable (lego.viz then renders with
    matplotlib). Use the "spawn" start method to get GL in workers.
    """

    def __init__(self) -> None:
        #: Held by whoever is using the renderer; see the class docstring.
        self.lock = threading.RLock()
        self._renderer: pyrender.OffscreenRenderer | None = None
        self._error: str | None = None
        self._pid: int | None = None

    # ---------------------------------------------------------------- state

    @property
    def error(self) -> str | None:
        """Why GL is unavailable, or None (available, or not tried yet)."""
        return self._error

    def _check_fork(self) -> None:
        # Called under the lock; see "Fork" in the class docstring.
        if self._pid is not None and self._pid != os.getpid():
            if self._renderer is not None:
                self._error = "this process was forked from one holding a GL context"
            self._renderer = None
        self._pid = os.getpid()

    def require(self) -> None:
        """Create the context if there is none yet; ``RuntimeError`` (with the reason) if GL is unavailable.

        A context costs ~0.1-0.3 s to create, so it is made once and kept.
        """
        with self.lock:
            self._check_fork()
            if self._error is not None:
                raise RuntimeError(f"pyrender/OpenGL is not available: {self._error}")
            if self._renderer is not None:
                return
            _import_torch_compiler_first()
            try:
                import pyrender

                r = pyrender.OffscreenRenderer(256, 256)
                self._detach(r)
            except Exception as exc:  # ImportError, EGL/GLX errors, missing drivers...
                self._error = f"{type(exc).__name__}: {exc}".strip()
                raise RuntimeError(
                    f"pyrender/OpenGL is not available: {self._error}. "
                    "Use backend='matplotlib' (or 'auto') or install an EGL/OSMesa driver."
                ) from exc
            self._renderer = r

    def available(self) -> bool:
        """True when the context exists or can be created (tried once, then remembered)."""
        try:
            self.require()
        except RuntimeError:
            return False
        return True

    # ---------------------------------------------------------------- use

    def renderer(self, size: int) -> pyrender.OffscreenRenderer:
        """The shared renderer, set to ``size`` x ``size`` pixels.

        One renderer serves every size: its framebuffers are reallocated when the
        size changes (about a millisecond). Hold :attr:`lock` from this call until
        after :meth:`release`; prefer :meth:`current`, which does that.

        Args:
            size: image side in pixels, a positive int.

        Raises:
            RuntimeError: GL is unavailable (see :attr:`error`).
        """
        if isinstance(size, bool) or not hasattr(size, "__index__") or size < 1:  # int or numpy integer
            raise ValueError(f"size must be a positive int, got {size!r}")
        size = int(size)
        with self.lock:
            self.require()
            r = self._renderer
            r.viewport_width = size
            r.viewport_height = size
            return r

    @staticmethod
    def _detach(r: pyrender.OffscreenRenderer) -> None:
        # pyrender's EGL make_uncurrent is a no-op, and EGL refuses to make a
        # context current in a second thread while the first still holds it
        # (EGL_BAD_ACCESS), so detach by hand.
        dpy = getattr(getattr(r, "_platform", None), "_egl_display", None)
        if dpy is not None:
            from OpenGL.EGL import EGL_NO_CONTEXT, EGL_NO_SURFACE, eglMakeCurrent

            eglMakeCurrent(dpy, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)

    def release(self) -> None:
        """Detach the context from the calling thread so another thread can render with it.

        Call after each render, still holding :attr:`lock`. A no-op without a
        context (or on non-EGL platforms, where pyrender manages currency itself).
        """
        with self.lock:
            if self._renderer is not None:
                self._detach(self._renderer)

    @contextmanager
    def current(self, size: int) -> Iterator[pyrender.OffscreenRenderer]:
        """``with gl.current(size) as r:`` hold the lock, get :meth:`renderer` at ``size`` px, release after.

        Raises:
            RuntimeError: GL is unavailable.
        """
        with self.lock:
            r = self.renderer(size)
            try:
                yield r
            finally:
                self.release()

    # ---------------------------------------------------------------- failure, teardown

    def disable(self, reason: str) -> bool:
        """Mark GL unavailable for the rest of the process and free the context.

        For drivers that create a context fine and only fail at the first draw
        (shader compile, missing extension): the caller pays that failure once.

        Args:
            reason: kept as :attr:`error` and quoted by later ``RuntimeError`` s.

        Returns:
            True if this call disabled it; False if it already was (the first
            reason is kept), so concurrent callers can tell who should report it.
        """
        with self.lock:
            if self._error is not None:
                return False
            self._error = str(reason)
            self.close()
            return True

    def reset(self) -> None:
        """Forget a remembered failure so the next use tries GL again; a live context is kept.

        For tests that simulate a failure with :meth:`disable` and must restore
        the shared context afterwards. It does not undo a fork (see the class
        docstring): a forked child still drops the parent's context.
        """
        with self.lock:
            self._error = None

    def close(self) -> None:
        """Free the context now (the next use makes a new one, unless disabled).

        Registered with ``atexit`` for the shared instance: freeing the context
        before interpreter teardown avoids EGL errors printed (or crashes) when
        the driver is unloaded with a context still alive. Never raises.
        """
        with self.lock:
            r, self._renderer = self._renderer, None
            if r is not None and self._pid == os.getpid():
                try:
                    r.delete()
                except Exception:  # a half-dead context (or one at exit) must not raise
                    pass

    def __repr__(self) -> str:
        if self._error is not None:
            state = f"unavailable: {self._error}"
        elif self._renderer is None:
            state = "not created"
        else:
            state = f"live, {self._renderer.viewport_width} px"
        return f"<OffscreenGL {state}>"


_SHARED = OffscreenGL()
atexit.register(_SHARED.close)


def gl_context() -> OffscreenGL:
    """The process's shared :class:`OffscreenGL` (the same object on every call)."""
    return _SHARED


def gl_available() -> bool:
    """True when a pyrender offscreen renderer can be created (tried once, then cached)."""
    return _SHARED.available()
