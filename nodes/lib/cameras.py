"""What a camera backend is, shared by the camera node and the backends outside it (the
simulation's, ``sim.camera``): the errors a capture raises and how a backend that a launch
file names as ``MODULE:CLASS`` is made."""

from __future__ import annotations

import importlib


class CameraError(RuntimeError):
    """A camera backend cannot start or a capture failed; the message says which and why."""


class CameraTimeout(CameraError):
    """A capture did not complete in time (may succeed when retried)."""


def load_backend(name: str, params: dict):
    """The backend ``CLASS(params)`` of ``name`` = ``"MODULE:CLASS"`` (``params``: the camera
    node's); ``CameraError`` naming what cannot be found."""
    module, _, cls = name.partition(":")
    try:
        factory = getattr(importlib.import_module(module), cls)
    except (ImportError, AttributeError) as e:
        raise CameraError(f"camera backend {name!r}: {type(e).__name__}: {e}") from None
    return factory(params)
