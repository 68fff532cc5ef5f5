"""Same-width integer arithmetic for numba kernels.

numba widens every small-integer operation to int64, which makes LLVM vectorize SGM's
int16 path costs in 8-byte lanes; these intrinsics keep the operand width (int16: 16 or 32
lanes a vector). Wrap-around semantics: callers keep values in range.
"""

from __future__ import annotations

from numba.core import types
from numba.extending import intrinsic


def _check(a, b):
    return isinstance(a, types.Integer) and a == b


@intrinsic
def add_(typingctx, a, b):
    """a + b in the operands' own integer type."""
    if not _check(a, b):
        return None
    return a(a, b), lambda context, builder, sig, args: builder.add(*args)


@intrinsic
def sub_(typingctx, a, b):
    """a - b in the operands' own integer type."""
    if not _check(a, b):
        return None
    return a(a, b), lambda context, builder, sig, args: builder.sub(*args)


@intrinsic
def min_(typingctx, a, b):
    """Signed minimum in the operands' own integer type."""
    if not _check(a, b):
        return None

    def codegen(context, builder, sig, args):
        x, y = args
        return builder.select(builder.icmp_signed("<", x, y), x, y)

    return a(a, b), codegen


@intrinsic
def shl_(typingctx, a, b):
    """a << b in the operands' own integer type."""
    if not _check(a, b):
        return None
    return a(a, b), lambda context, builder, sig, args: builder.shl(*args)


@intrinsic
def or_(typingctx, a, b):
    """a | b in the operands' own integer type."""
    if not _check(a, b):
        return None
    return a(a, b), lambda context, builder, sig, args: builder.or_(*args)
