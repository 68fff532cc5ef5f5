"""regolab messages: the schema table (``types.SCHEMAS``) and the codec (``codec``)."""
from .codec import (WIRE_VERSION, DecodeError, EncodeError, Header, Message, decode, encode,
                    peek_type)
from .types import SCHEMAS, Schema, register

__all__ = ["encode", "decode", "peek_type", "Message", "Header", "DecodeError", "EncodeError",
           "SCHEMAS", "Schema", "register", "WIRE_VERSION"]
