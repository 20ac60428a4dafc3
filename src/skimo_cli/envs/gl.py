"""Choose MuJoCo's OpenGL backend for offscreen rendering, and explain when none works.

MuJoCo reads ``MUJOCO_GL`` once, when ``mujoco`` is first imported
(``mujoco/rendering/classic/gl_context.py``), so the choice has to be made before that import.
:func:`select_mujoco_gl` is therefore called by ``skimo_cli/envs/__init__.py`` before any
environment module (all of which import mujoco) is loaded.

Rules (environments.md, "Rendering offscreen on CPU"):

* a non-empty ``MUJOCO_GL`` set by the user is respected as is; so is ``PYOPENGL_PLATFORM``
  set to ``egl`` or ``osmesa`` (MuJoCo's backend must agree with it);
* otherwise, on Linux, ``egl`` if ``libEGL.so.1`` loads (Debian ``libegl1 libegl-mesa0
  libgl1-mesa-dri``; works on Mesa llvmpipe without a display), else ``osmesa`` if a
  ``libOSMesa.so*`` loads (Debian ``libosmesa6``);
* otherwise the variable is left unset and the reason is remembered, so that
  :func:`require_offscreen_gl` can raise a one-line :class:`EnvironmentSetupError` naming the
  packages to install. On macOS and Windows MuJoCo's own default (CGL / WGL through GLFW) is
  left alone.

A ``MUJOCO_GL`` naming a library that is not installed makes ``import mujoco`` itself fail;
environment modules turn that into the same kind of one-line error with
:func:`mujoco_import_error`. Nothing here imports mujoco; :func:`make_renderer` imports it
lazily.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform
import sys
from dataclasses import dataclass
from typing import Any

from skimo_cli.errors import EnvironmentSetupError

EGL_HINT = "apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri"
OSMESA_HINT = "apt-get install libosmesa6"
_DISABLED = ("disable", "disabled", "off", "false", "0")
_EGL_LIBS = ("libEGL.so.1", "libEGL.so")
_OSMESA_LIBS = ("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so")


@dataclass
class GLSelection:
    """What :func:`select_mujoco_gl` decided.

    ``backend`` is the value of ``MUJOCO_GL`` after selection (``None`` when unset);
    ``source`` is ``"environment"`` (set by the user), ``"auto"`` (chosen here) or ``"none"``;
    ``reason`` explains an unset or possibly ineffective choice.
    """

    backend: str | None
    source: str
    reason: str = ""


_selection: GLSelection | None = None


def _loads(names: tuple[str, ...]) -> str | None:
    """The first library name in ``names`` that ctypes can load, else None."""
    for name in names:
        try:
            ctypes.CDLL(name)
        except OSError:
            continue
        return name
    return None


def _osmesa_loads() -> str | None:
    found = _loads(_OSMESA_LIBS)
    if found is None:
        found_path = ctypes.util.find_library("OSMesa")
        if found_path and _loads((found_path,)):
            found = found_path
    return found


def select_mujoco_gl() -> GLSelection:
    """Set ``MUJOCO_GL`` for offscreen rendering unless the user already chose (idempotent).

    Returns the :class:`GLSelection`; the first call decides, later calls return it unchanged
    (re-probing after mujoco has been imported would have no effect anyway).
    """
    global _selection
    if _selection is not None:
        return _selection
    user = os.environ.get("MUJOCO_GL", "").strip().lower()
    if user:
        missing = ""
        if user == "egl" and _loads(_EGL_LIBS) is None:
            missing = "MUJOCO_GL=egl but libEGL.so.1 cannot be loaded"
        elif user == "osmesa" and _osmesa_loads() is None:
            missing = "MUJOCO_GL=osmesa but libOSMesa.so cannot be loaded"
        _selection = GLSelection(user, "environment", missing)
        return _selection
    late = "mujoco" in sys.modules
    late_note = (
        " (mujoco was imported before skimo_cli.envs, so this choice cannot take effect)"
        if late
        else ""
    )
    pyopengl = os.environ.get("PYOPENGL_PLATFORM", "").strip().lower()
    if pyopengl in ("egl", "osmesa"):
        # MuJoCo's egl/osmesa modules refuse a PYOPENGL_PLATFORM other than their own
        os.environ["MUJOCO_GL"] = pyopengl
        _selection = GLSelection(pyopengl, "environment", f"from PYOPENGL_PLATFORM{late_note}")
        return _selection
    if platform.system() != "Linux":
        _selection = GLSelection(None, "none", f"left to MuJoCo's default on {platform.system()}")
        return _selection
    egl = _loads(_EGL_LIBS)
    if egl is not None:
        os.environ["MUJOCO_GL"] = "egl"
        _selection = GLSelection("egl", "auto", f"{egl} loads{late_note}")
        return _selection
    osmesa = _osmesa_loads()
    if osmesa is not None:
        os.environ["MUJOCO_GL"] = "osmesa"
        _selection = GLSelection(
            "osmesa", "auto", f"libEGL.so.1 missing, {osmesa} loads{late_note}"
        )
        return _selection
    _selection = GLSelection(None, "none", "neither libEGL.so.1 nor libOSMesa.so could be loaded")
    return _selection


def gl_status() -> dict[str, Any]:
    """The selection as a plain dict (for ``skimo doctor``-style reports)."""
    sel = select_mujoco_gl()
    return {"backend": sel.backend, "source": sel.source, "reason": sel.reason}


def _hint(backend: str | None) -> str:
    if backend == "egl":
        return f"install EGL: {EGL_HINT}"
    if backend == "osmesa":
        return f"install OSMesa: {OSMESA_HINT}"
    return f"install EGL ({EGL_HINT}) or OSMesa ({OSMESA_HINT}, then set MUJOCO_GL=osmesa)"


def require_offscreen_gl() -> str | None:
    """Raise :class:`EnvironmentSetupError` when offscreen rendering cannot work.

    Returns the backend (``egl``, ``osmesa``, or ``None`` on macOS/Windows, where MuJoCo's
    default context is used). The check is static; :func:`make_renderer` also turns a failing
    context creation into the same kind of error.
    """
    sel = select_mujoco_gl()
    if sel.backend in _DISABLED:
        raise EnvironmentSetupError(
            f"offscreen rendering is disabled (MUJOCO_GL={sel.backend}); unset MUJOCO_GL or set "
            f"MUJOCO_GL=egl ({EGL_HINT})"
        )
    if sel.backend is None and platform.system() == "Linux":
        raise EnvironmentSetupError(
            f"offscreen rendering needs OpenGL but {sel.reason}: {_hint(None)}"
        )
    return sel.backend


def mujoco_import_error(exc: BaseException) -> EnvironmentSetupError:
    """The error to raise when ``import mujoco`` itself fails.

    A ``MUJOCO_GL`` whose library is missing makes MuJoCo's import crash (for ``osmesa``
    without libOSMesa, PyOpenGL raises AttributeError), so environment modules import mujoco
    inside ``try`` and raise this instead.
    """
    sel = select_mujoco_gl()
    detail = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    why = f"{sel.reason}; " if sel.reason else ""
    unset = ", or unset MUJOCO_GL to let skimo choose" if sel.source == "environment" else ""
    return EnvironmentSetupError(
        f"importing mujoco failed with MUJOCO_GL={sel.backend} ({type(exc).__name__}"
        f"{': ' + detail if detail else ''}); {why}{_hint(sel.backend)}{unset}"
    )


def make_renderer(model: Any, height: int, width: int) -> Any:
    """A ``mujoco.Renderer`` for ``model``, or :class:`EnvironmentSetupError` with a fix.

    Grows ``model.vis.global_.offwidth/offheight`` when the requested image is larger than the
    model's offscreen buffer (MuJoCo would raise ValueError otherwise).
    """
    backend = require_offscreen_gl()
    import mujoco

    vis = model.vis.global_
    vis.offwidth = max(int(vis.offwidth), int(width))
    vis.offheight = max(int(vis.offheight), int(height))
    try:
        return mujoco.Renderer(model, height=int(height), width=int(width))
    except Exception as e:  # any GL/context failure: ImportError, RuntimeError, OSError...
        detail = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise EnvironmentSetupError(
            f"offscreen rendering failed (MUJOCO_GL={backend}: {type(e).__name__}"
            f"{': ' + detail if detail else ''}); {_hint(backend)}"
        ) from e
