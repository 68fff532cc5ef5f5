"""The regolab node runtime: ``Node`` (nodes/README.md), topics (``Publisher``, ``Subscriber``),
services (``call``), the run directory (``registry``), the launcher and the ``regolab`` CLI."""

from .node import Event, Node, set_parent_death_signal
from .params import Param, ParamError
from .registry import POLICIES, resolve_run_dir
from .services import ServiceError, call
from .transport import Publisher, Subscriber, TransportError

__all__ = [
    "Node",
    "Event",
    "Publisher",
    "Subscriber",
    "call",
    "ServiceError",
    "Param",
    "ParamError",
    "TransportError",
    "POLICIES",
    "resolve_run_dir",
    "set_parent_death_signal",
]
