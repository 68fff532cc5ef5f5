"""Shared memory for the large arrays of messages between the processes of one host.

Why: ZeroMQ over ``ipc://`` pushes every byte through a Unix socket, kernel copies and all,
far below a memcpy for messages of megabytes (tests/bench/bench_transport.py, README). For a
message with large arrays the publisher instead copies them once into a *segment*, a file in
``/dev/shm`` from a pool it reuses, and ZeroMQ carries only a short descriptor. The subscriber
maps the segment (once per segment, cached) and decodes read-only arrays that are views on it;
when the last of them is garbage collected, it sends the publisher a release and the segment
is free again. ``Publisher.loan`` goes further: the producer writes straight into a segment and
the send copies nothing at all.

Never blocking, never dropping: a message for which no segment is free (subscribers that keep
their messages, a full ``/dev/shm``) travels inline as before.

Wire: ``[SHM_MARK + msgpack([pool, path, index, seq, entries, readers]), header, frame, ...]``
where each moved frame is sent empty and ``entries`` lists ``[frame_index, offset, length]``
in the segment. ``readers`` are the tokens of the subscribers the publisher waits a release
from. A subscriber not in that list (one that connected during the send) copies its arrays out
at once and checks the segment's sequence number before and after (a seqlock), so it can never
read a reused segment unknowingly.

Upstream (subscriber to publisher), on the XSUB/DEALER side of the topic's socket:
``CREDIT + token + pid`` (work topics, with each request for a message; lossless topics
subscribe to ``TOKEN_TOPIC + token + pid``, so that XPUB also reports their departure),
``RELEASE + pool + token + (index, seq)*``. A reader that leaves holding segments is a
*departed* reader: its segments are taken back when its process is gone.
"""

from __future__ import annotations

import atexit
import collections
import logging
import mmap
import os
import struct
import weakref
from pathlib import Path

import msgpack
import numpy as np

from messages import DecodeError
from messages.codec import frame_view

log = logging.getLogger("regolab.shm")

SHM_MARK = b"\xc1SHM"  # 0xc1 never starts a msgpack header: cannot be a message
RELEASE = b"\x03R"
TOKEN_TOPIC = b"\xc2"  # 0xc2 never starts a frame 0: a subscription that matches nothing
MIN_FRAME_BYTES = 64 << 10  # smaller arrays travel inline: the descriptor would cost more
POOL_SEGMENTS = 24  # > 2 x (send + receive high-water mark) + what a node holds
POOL_BYTES = 768 << 20
ALIGN = 64
HEADER_BYTES = 64  # u64 magic, u64 seqlock sequence (odd while written)
MAGIC = 0x4D48534C4F474552  # b"REGOLSHM" little-endian
_ENTRY = struct.Struct("<IQ")
_PID = struct.Struct("<I")
_counter = iter(range(1 << 62))
_POPULATE = getattr(mmap, "MAP_POPULATE", 0)
_pools: weakref.WeakSet[SegmentPool] = weakref.WeakSet()
_swept = False  # segments of dead processes removed once per process


def shm_root() -> Path:
    """Where segments live: ``$REGOLAB_SHM_DIR``, else ``/dev/shm``."""
    return Path(os.environ.get("REGOLAB_SHM_DIR", "/dev/shm")).absolute()


def shm_dir() -> Path | None:
    """``shm_root()`` for a publisher, or None when shared memory is switched off
    (``REGOLAB_SHM=0``) or the directory is not writable: then everything travels inline."""
    if os.environ.get("REGOLAB_SHM", "1") == "0":
        return None
    d = shm_root()
    return d if d.is_dir() and os.access(d, os.W_OK) else None


def segment_prefix(run_dir: Path | None) -> str:
    """File-name prefix of the segments of a run (the launcher removes them at the end);
    with None, the prefix of every run's of this user."""
    import hashlib

    if run_dir is None:
        return f"regolab-{os.getuid()}-"
    return f"regolab-{os.getuid()}-{hashlib.sha1(str(run_dir).encode()).hexdigest()[:10]}-"


def remove_segments(run_dir: Path | None, only_dead: bool = False) -> int:
    """Unlink the segments of ``run_dir`` (None: of every run), ``only_dead``: only those
    whose publisher's process is gone (a SIGKILL leaves its segments behind)."""
    from .registry import pid_alive

    d = shm_dir()
    if d is None:
        return 0
    n = 0
    prefix = segment_prefix(None)
    for f in d.glob(segment_prefix(run_dir) + "*"):
        try:
            pid = int(f.name[len(prefix) :].split("-")[1])  # <run hash>-<pid>-<n>-<index>
        except (ValueError, IndexError):
            continue
        if only_dead and pid_alive(pid):
            continue
        try:
            f.unlink()
            n += 1
        except OSError:
            pass
    return n


def _nbytes(frame) -> int:
    nb = getattr(frame, "nbytes", None)
    if nb is None:
        nb = len(frame_view(frame))
    return nb


def _aligned(n: int) -> int:
    return (n + ALIGN - 1) // ALIGN * ALIGN


class _Segment:
    __slots__ = ("index", "path", "size", "mm", "data", "head", "holders", "loaned", "used")

    def __init__(self, index: int, path: Path, size: int):
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            # reserve the pages now: a write into a tmpfs mapping without backing is a SIGBUS
            os.posix_fallocate(fd, 0, size)
            # page tables filled now, not by faults during the first sends
            self.mm = mmap.mmap(fd, size, flags=mmap.MAP_SHARED | _POPULATE)
        except OSError:
            os.close(fd)
            path.unlink(missing_ok=True)
            raise
        os.close(fd)
        self.index, self.path, self.size = index, path, size
        self.data = np.frombuffer(self.mm, np.uint8)
        self.head = self.data[:16].view(np.uint64)
        self.head[0] = MAGIC
        self.head[1] = 0
        self.holders: set[bytes] = set()
        self.loaned = False
        self.used = 0  # when last handed out: the most recent is the likeliest in cache

    @property
    def free(self) -> bool:
        return not self.holders and not self.loaned

    def close(self) -> None:
        self.path.unlink(missing_ok=True)
        if not hasattr(self, "data"):
            return  # closed already
        del self.data, self.head  # views of the mapping: it cannot be closed while they live
        try:
            self.mm.close()
        except BufferError:  # a loaned array still points into it: unmapped with it
            pass


class SegmentPool:
    """A publisher's segments. ``put(frames, readers)`` -> wire frames or None (send inline);
    ``loan(nbytes)`` -> a writable uint8 array in a segment; ``release`` / ``reader_joined`` /
    ``reader_left`` keep the books from the subscribers' upstream messages."""

    def __init__(
        self,
        directory: Path,
        prefix: str,
        *,
        max_segments: int = POOL_SEGMENTS,
        max_bytes: int = POOL_BYTES,
    ):
        self.directory, self.prefix = Path(directory), prefix
        self.id = os.urandom(8)
        self.max_segments, self.max_bytes = max_segments, max_bytes
        self.segments: dict[int, _Segment] = {}
        self.readers: dict[bytes, int] = {}  # token -> pid
        self.departed: dict[bytes, int] = {}  # token -> pid of readers gone holding segments
        self.sent = self.inline = 0
        self.released = 0  # segments that came back
        self.starved = False  # a wait for a segment timed out and none came back since
        self._next = 0
        self._uses = 0
        self._broken = False
        _pools.add(self)
        # a pool dropped without close (its publisher garbage collected): its files go with it
        weakref.finalize(self, _unlink, self.segments).atexit = False
        global _swept
        if not _swept:
            _swept = True
            remove_segments(None, only_dead=True)

    # -- books ----------------------------------------------------------------------------

    def reader_joined(self, token: bytes, pid: int) -> None:
        self.readers[token] = pid

    def reader_left(self, token: bytes) -> None:
        """A reader disconnected. Its segments stay taken until its process is gone: it may
        still read arrays of messages it received."""
        pid = self.readers.pop(token, None)
        if pid is not None and any(token in s.holders for s in self.segments.values()):
            self.departed[token] = pid
            self._reclaim()

    def release(self, msg: bytes) -> None:
        """One upstream RELEASE message (ignored if it is for another publisher's pool)."""
        if msg[2:10] != self.id:
            return
        token = msg[10:18]
        for off in range(18, len(msg) - _ENTRY.size + 1, _ENTRY.size):
            index, seq = _ENTRY.unpack_from(msg, off)
            seg = self.segments.get(index)
            if seg is not None and int(seg.head[1]) == seq:  # a closed one is not in segments
                seg.holders.discard(token)
                if seg.free:
                    self.released += 1
                    self.starved = False

    def _reclaim(self) -> None:
        """Take back the segments of readers whose process is gone (killed: never released)."""
        from .registry import pid_alive

        gone = [
            t for t, pid in [*self.departed.items(), *self.readers.items()] if not pid_alive(pid)
        ]
        for t in gone:
            self.departed.pop(t, None)
            self.readers.pop(t, None)
            for s in self.segments.values():
                s.holders.discard(t)

    # -- segments -------------------------------------------------------------------------

    def _create(self, size: int) -> _Segment | None:
        index = self._next
        self._next += 1
        path = self.directory / f"{self.prefix}{os.getpid()}-{next(_counter)}-{index}"
        try:
            seg = _Segment(index, path, size)
        except OSError as e:
            log.warning(
                "shared memory: cannot make a %d MiB segment in %s (%s); large messages "
                "travel inline",
                size >> 20,
                self.directory,
                e,
            )
            self._broken = True
            return None
        self.segments[index] = seg
        return seg

    def _acquire(self, nbytes: int) -> _Segment | None:
        if self._broken:
            return None
        for attempt in range(2):
            fitting = [s for s in self.segments.values() if s.free and s.size >= nbytes]
            if fitting:
                seg = min(fitting, key=lambda s: (s.size, -s.used))
                self._uses += 1
                seg.used = self._uses
                return seg
            size = max(1 << 20, (nbytes + (1 << 20) - 1) >> 20 << 20)
            total = sum(s.size for s in self.segments.values())
            if len(self.segments) >= self.max_segments or total + size > self.max_bytes:
                # make room: a free segment that is too small gives way to a big enough one
                small = [s for s in self.segments.values() if s.free]
                if small and total - small[0].size + size <= self.max_bytes:
                    self.segments.pop(small[0].index).close()
                    return self._create(size)
                if attempt == 0:
                    self._reclaim()
                    continue
                return None
            return self._create(size)
        return None

    def _get(self, nbytes: int, wait) -> _Segment | None:
        seg = self._acquire(nbytes)
        while seg is None and wait is not None and not self.starved:
            released = self.released
            wait()
            seg = self._acquire(nbytes)
            self.starved = seg is None and self.released == released
        return seg

    def loan(self, nbytes: int, wait=None) -> np.ndarray | None:
        """A writable array of ``nbytes`` in a segment (None if none can be had; ``wait`` as
        for ``put``): fill it and send the arrays made from it, the send then copies nothing."""
        seg = self._get(HEADER_BYTES + _aligned(nbytes), wait)
        if seg is None:
            return None
        seg.loaned = True
        seg.head[1] += 1  # odd: being written
        return seg.data[HEADER_BYTES : HEADER_BYTES + nbytes]

    def _loaned_segment(self, addr: int, n: int) -> tuple[_Segment, int] | None:
        for s in self.segments.values():
            if s.loaned:
                base = s.data.ctypes.data
                if base + HEADER_BYTES <= addr and addr + n <= base + s.size:
                    return s, addr - base
        return None

    def put(self, frames: list, readers: set[bytes] | None = None, wait=None) -> list | None:
        """The wire frames of a message whose large array frames go through a segment, or
        None if it has none or no segment is free (then it goes inline).

        ``wait()``, if given, is called when every segment is taken: it waits a little for
        releases (the pool counts what comes back). Readers release a message when they take the
        next, so a stream needs only a short wait; readers that keep their messages make it
        time out once, and then messages go inline at once until a segment comes back."""
        big = [i for i in range(1, len(frames)) if _nbytes(frames[i]) >= MIN_FRAME_BYTES]
        if not big:
            return None
        readers = set(self.readers) if readers is None else readers
        views = {i: np.frombuffer(frame_view(frames[i]), np.uint8) for i in big}
        seg, entries = None, []
        first = (
            self._loaned_segment(views[big[0]].ctypes.data, views[big[0]].nbytes)
            if self.segments
            else None
        )
        if first is not None:
            # a loaned segment: the frames that live in it are not copied, the others go inline
            seg = first[0]
            for i in big:
                hit = self._loaned_segment(views[i].ctypes.data, views[i].nbytes)
                if hit is not None and hit[0] is seg:
                    entries.append([i, hit[1], views[i].nbytes])
            seg.loaned = False
            seg.head[1] += 1 if int(seg.head[1]) % 2 else 2
        else:
            seg = self._get(HEADER_BYTES + sum(_aligned(views[i].nbytes) for i in big), wait)
            if seg is None:
                self.inline += 1
                return None
            seg.head[1] += 1  # odd while written
            off = HEADER_BYTES
            for i in big:
                n = views[i].nbytes
                np.copyto(seg.data[off : off + n], views[i])
                entries.append([i, off, n])
                off += _aligned(n)
            seg.head[1] += 1  # even: complete
        seg.holders = set(readers)
        self.sent += 1
        moved = {e[0] for e in entries}
        desc = msgpack.packb(
            [self.id, str(seg.path), seg.index, int(seg.head[1]), entries, sorted(readers)],
            use_bin_type=True,
        )
        return [
            SHM_MARK + desc,
            frames[0],
            *(b"" if i in moved else frames[i] for i in range(1, len(frames))),
        ]

    def undo(self, wire: list) -> None:
        """The message of ``wire`` was not sent after all: its segment is free again."""
        _, _, index, seq, _, _ = msgpack.unpackb(frame_view(wire[0])[len(SHM_MARK) :], raw=False)
        seg = self.segments.get(index)
        if seg is not None and int(seg.head[1]) == seq:
            seg.holders.clear()

    def close(self) -> None:
        for s in self.segments.values():
            s.close()
        self.segments.clear()

    def close_free(self, exiting: bool = False) -> None:
        """Unlink the segments no reader holds (every reader has them mapped or is gone);
        ``exiting``: readers in this process count as gone."""
        self._reclaim()
        if exiting:
            for t in [t for t, pid in self.readers.items() if pid == os.getpid()]:
                for s in self.segments.values():
                    s.holders.discard(t)
        for index in [i for i, s in self.segments.items() if s.free]:
            self.segments.pop(index).close()

    def stats(self) -> dict:
        return {
            "segments": len(self.segments),
            "bytes": sum(s.size for s in self.segments.values()),
            "busy": sum(not s.free for s in self.segments.values()),
            "sent": self.sent,
            "inline": self.inline,
        }


@atexit.register
def _close_free_at_exit() -> None:
    # runs after transport's flush at exit (registered before it): pools of publishers never
    # closed leave no file that nobody reads; held ones are swept once their readers are gone
    for pool in list(_pools):
        try:
            pool.close_free(exiting=True)
        except Exception:
            pass


def _unlink(segments: dict) -> None:
    for s in list(segments.values()):
        s.path.unlink(missing_ok=True)


class _Lease:
    """The memory of one received message's segment; numpy arrays made from it (its array
    frames) keep it alive, and when the last is gone it queues the release."""

    __slots__ = ("__array_interface__", "keep", "queue", "entry")
    __array_interface__: dict
    keep: np.ndarray
    queue: collections.deque
    entry: tuple[bytes, int, int]

    def __del__(self):
        self.queue.append(self.entry)


class SegmentReader:
    """A subscriber's side: ``open(frames)`` turns a shared-memory message into plain frames
    (views on the segment); ``releases()`` gives the upstream messages to send."""

    MAX_MAPS = 64

    def __init__(self, token: bytes):
        self.token = token
        self.maps: collections.OrderedDict[str, np.ndarray] = collections.OrderedDict()
        self.queue: collections.deque = collections.deque()  # (pool, index, seq) of dead leases

    def _map(self, path: str) -> np.ndarray:
        data = self.maps.get(path)
        if data is not None:
            self.maps.move_to_end(path)
            return data
        where = shm_root()
        if Path(path).parent != where or not Path(path).name.startswith("regolab-"):
            raise DecodeError(f"shared-memory segment {path!r} is not a regolab segment in {where}")
        try:
            fd = os.open(path, os.O_RDONLY)
        except OSError as e:
            raise DecodeError(
                f"shared-memory segment {path} cannot be opened ({e.strerror}): "
                f"its publisher is gone"
            ) from None
        try:
            mm = mmap.mmap(fd, 0, flags=mmap.MAP_SHARED | _POPULATE, prot=mmap.PROT_READ)
        except (OSError, ValueError) as e:
            raise DecodeError(f"shared-memory segment {path} cannot be mapped: {e}") from None
        finally:
            os.close(fd)
        data = np.frombuffer(mm, np.uint8)
        if data.nbytes < HEADER_BYTES or int(data[:8].view(np.uint64)[0]) != MAGIC:
            raise DecodeError(f"shared-memory segment {path} is not a regolab segment")
        self.maps[path] = data
        while len(self.maps) > self.MAX_MAPS:
            self.maps.popitem(last=False)  # unmapped when no array points into it any more
        return data

    def open(self, frames: list) -> list:
        """Frames of a received shared-memory message -> the frames of the message itself.
        Raises DecodeError for a bad descriptor or a segment that cannot be read."""
        try:
            pool, path, index, seq, entries, readers = msgpack.unpackb(
                frame_view(frames[0])[len(SHM_MARK) :], raw=False
            )
            entries = [(int(i), int(o), int(n)) for i, o, n in entries]
            if not (
                isinstance(pool, bytes)
                and isinstance(path, str)
                and isinstance(index, int)
                and isinstance(seq, int)
                and isinstance(readers, list)
            ):
                raise TypeError("descriptor fields of the wrong type")
        except Exception as e:  # msgpack raises many kinds; anything malformed is one error
            raise DecodeError(f"bad shared-memory descriptor: {type(e).__name__}: {e}") from None
        data = self._map(path)
        out = list(frames[1:])
        listed = self.token in readers
        head = data[:16].view(np.uint64)
        if int(head[1]) != seq:
            raise DecodeError(
                f"shared-memory segment {path} was reused before this message was read "
                f"(sequence {int(head[1])}, expected {seq})"
            )
        for i, off, n in entries:
            if not (1 <= i < len(out) and HEADER_BYTES <= off and off + n <= data.nbytes):
                raise DecodeError(f"shared-memory descriptor entry {[i, off, n]} is out of range")
        if listed:
            # one lease for the message's segment, every array frame a view on it: the segment
            # goes back when the last of them is gone, not the first
            lease = _Lease()
            lease.keep, lease.queue, lease.entry = data, self.queue, (pool, index, seq)
            lease.__array_interface__ = {
                "shape": (data.nbytes,),
                "typestr": "|u1",
                "version": 3,
                "data": (data.ctypes.data, True),
            }
            whole = np.asarray(lease)
        for i, off, n in entries:
            out[i] = whole[off : off + n] if listed else data[off : off + n].copy()
        if not listed and int(head[1]) != seq:
            raise DecodeError(f"shared-memory segment {path} was reused while it was read")
        return out

    def releases(self) -> list[bytes]:
        """The RELEASE messages for every lease that died since the last call (one per pool)."""
        if not self.queue:
            return []
        by_pool: dict[bytes, list[bytes]] = {}
        while self.queue:
            pool, index, seq = self.queue.popleft()
            by_pool.setdefault(pool, []).append(_ENTRY.pack(index, seq))
        # one release per segment even if several arrays of a message lived in it
        return [
            RELEASE + pool + self.token + b"".join(dict.fromkeys(e)) for pool, e in by_pool.items()
        ]


def struct_pid() -> bytes:
    return _PID.pack(os.getpid())


def token_subscription(token: bytes) -> bytes:
    """The XSUB subscription that names this reader to an XPUB (and its pid)."""
    return b"\x01" + TOKEN_TOPIC + token + _PID.pack(os.getpid())


def parse_reader(msg: bytes, offset: int) -> tuple[bytes, int] | None:
    """(token, pid) from a hello or token subscription, the token starting at ``offset``."""
    if len(msg) < offset + 8 + _PID.size:
        return None
    return bytes(msg[offset : offset + 8]), _PID.unpack_from(msg, offset + 8)[0]
