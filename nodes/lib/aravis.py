"""Aravis (GenICam over GigE Vision and USB3 Vision) through PyGObject, for the camera node's
genicam backend and the simulation's fake GigE cameras."""

from __future__ import annotations


class AravisUnavailable(RuntimeError):
    """Aravis cannot be loaded on this machine: the text says what to install."""


def load_aravis():
    """The ``Aravis`` 0.8 module; ``AravisUnavailable`` saying what to install when it is absent."""
    try:
        import gi
    except ImportError:
        raise AravisUnavailable(
            "genicam backend: PyGObject is not installed (pip install "
            "'PyGObject<3.51', with Debian's libgirepository1.0-dev and "
            "libcairo2-dev; `make setup` does it)"
        ) from None
    try:
        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis
    except (ValueError, ImportError) as e:
        raise AravisUnavailable(
            f"genicam backend: the Aravis 0.8 typelib is not installed "
            f"(Debian: apt-get install gir1.2-aravis-0.8; {e})"
        ) from None
    return Aravis
