"""regolab messages: the schema table (``types.SCHEMAS``) and the codec (``codec``)."""

from .codec import (
    WIRE_VERSION,
    DecodeError,
    EncodeError,
    Header,
    Message,
    decode,
    encode,
    pack_frames,
    peek_header,
    peek_type,
    unpack_frames,
)
from .types import SCHEMAS, Schema, register

__all__ = [
    "encode",
    "decode",
    "peek_header",
    "peek_type",
    "pack_frames",
    "unpack_frames",
    "Message",
    "Header",
    "DecodeError",
    "EncodeError",
    "SCHEMAS",
    "Schema",
    "register",
    "WIRE_VERSION",
]
