"""Offscreen OpenGL: which backend a renderer opens on, and the message where none opens.

MuJoCo chooses its GL backend once, when ``mujoco`` is first imported (``MUJOCO_GL``), and this
package imports MuJoCo long before anything is drawn. So :func:`open_renderer` chooses the
backend itself when it opens a renderer: the one ``MUJOCO_GL`` names (``egl``, ``osmesa`` or
``glfw``), else EGL (Mesa's software EGL needs neither a display nor a GPU), then OSMesa. Where
none opens, :class:`RenderUnavailable` names the Debian packages to install.
"""
from __future__ import annotations

import contextlib
import ctypes.util
import importlib
import os
import sys
from typing import Any, Iterator, Sequence

from magcla_ros.core.render.settings import check_size

BACKENDS: dict[str, tuple[str | None, str]] = {
    'egl': ('EGL', 'mujoco.egl'),
    'osmesa': ('OSMesa', 'mujoco.osmesa'),
    'glfw': (None, 'mujoco.glfw'),
}
"""Backend -> (the library it needs, the MuJoCo module holding its ``GLContext``)."""
DEFAULT_BACKENDS = ('egl', 'osmesa')
DEBIAN_PACKAGES = {'egl': 'libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri', 'osmesa': 'libosmesa6'}


class RenderUnavailable(RuntimeError):
    """No offscreen OpenGL backend could be opened; the message says what to install."""


def backend_order() -> list[str]:
    """Backends to try: the one ``MUJOCO_GL`` names, else EGL then OSMesa."""
    chosen = os.environ.get('MUJOCO_GL', '').strip().lower()
    if chosen == 'glx':
        chosen = 'glfw'
    return [chosen] if chosen in BACKENDS else list(DEFAULT_BACKENDS)


def _context_class(backend: str) -> Any:
    """Import ``backend``'s ``GLContext``; ``OSError``/``ImportError`` if it cannot load."""
    library, module = BACKENDS[backend]
    # Checked first: importing mujoco.egl binds PyOpenGL to EGL for the whole process, which
    # would keep OSMesa from loading after it.
    if library is not None and ctypes.util.find_library(library) is None:
        raise OSError(f'lib{library} is not installed')
    return importlib.import_module(module).GLContext


@contextlib.contextmanager
def _renderer_context(context_class: Any) -> Iterator[None]:
    """Make ``mujoco.Renderer`` create its GL context with ``context_class`` meanwhile.

    The renderer takes the class from the module MuJoCo chose it in at import time; a scene
    must use the backend chosen here instead.
    """
    import mujoco

    holder = getattr(sys.modules[mujoco.Renderer.__module__], 'gl_context', None)
    if holder is None:
        yield
        return
    missing = object()
    saved = getattr(holder, 'GLContext', missing)
    holder.GLContext = context_class
    try:
        yield
    finally:
        if saved is missing:
            del holder.GLContext
        else:
            holder.GLContext = saved


def open_renderer(model: Any, width: int, height: int) -> tuple[Any, str]:
    """Open a ``mujoco.Renderer`` of ``model`` on the first backend that works; and its name.

    ``RenderUnavailable`` (naming what each backend said and the packages to install) if none.
    """
    import mujoco

    check_size(width, height)
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
    errors = []
    order = backend_order()
    for backend in order:
        try:
            context_class = _context_class(backend)
            with _renderer_context(context_class):
                return mujoco.Renderer(model, height, width), backend
        except Exception as error:  # noqa: B902 - ImportError, OSError, EGL/GLFW errors
            errors.append(f'{backend}: {str(error).strip() or type(error).__name__}')
    raise RenderUnavailable(unavailable_message(errors, order))


def check_rendering() -> str:
    """Open (and close) a tiny renderer: the backend's name, or ``RenderUnavailable``.

    What ``magcla launch --camera`` asks before it starts anything.
    """
    import mujoco

    renderer, backend = open_renderer(mujoco.MjModel.from_xml_string('<mujoco/>'), 16, 16)
    renderer.close()
    return backend


def unavailable_message(errors: Sequence[str], tried: Sequence[str]) -> str:
    """Return the one message of a machine where no offscreen OpenGL opens."""
    packages = ' or '.join(f'{DEBIAN_PACKAGES[b]} ({"EGL" if b == "egl" else "OSMesa"})'
                           for b in tried if b in DEBIAN_PACKAGES) or \
        f'{DEBIAN_PACKAGES["egl"]} (EGL)'
    fallback = '' if 'osmesa' not in tried else '; with OSMesa, run with MUJOCO_GL=osmesa'
    return (f'cannot draw the hand: no offscreen OpenGL opened ({"; ".join(errors)}). '
            f'Install Mesa\'s software OpenGL: sudo apt-get install {packages}{fallback}. '
            'Nothing else of magcla_ros needs OpenGL.')
