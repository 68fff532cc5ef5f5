"""Which frames are matched: along-track pairs of the same camera.

Each image is matched with the previous two and the next two images of the same camera
along the track (the overlap across the track is too small): the pairs (i, i + 1) and
(i, i + 2) of each camera's stations in order, the earlier image the reference (left).
Pair ids are stable (``"<camera>/<station_a>-<station_b>"``), the same in every pass and
every re-send, so that a consumer can drop a depth map it already has.
"""

from __future__ import annotations

from collections.abc import Iterable


def pair_id(camera: str, station_a: int, station_b: int) -> str:
    return f"{camera}/{int(station_a)}-{int(station_b)}"


def along_track_pairs(stations: Iterable[int], reach: int = 2) -> list[tuple[int, int]]:
    """(a, b) station pairs of one camera with 1 <= b - a <= ``reach`` among ``stations``
    (station numbers run along the track)."""
    if reach < 1:
        raise ValueError(f"reach must be >= 1, got {reach}")
    s = sorted(set(int(v) for v in stations))
    have = set(s)
    return [(a, a + k) for a in s for k in range(1, reach + 1) if a + k in have]


def pairs_with(station: int, known: Iterable[int], reach: int = 2) -> list[tuple[int, int]]:
    """The pairs that ``station`` forms with the ``known`` stations of its camera, as
    (earlier, later): used when frames arrive one by one (in any order) and each pair is
    computed as soon as both of its frames are there."""
    have = set(int(v) for v in known)
    st = int(station)
    return [(st - k, st) for k in range(reach, 0, -1) if st - k in have] + [
        (st, st + k) for k in range(1, reach + 1) if st + k in have
    ]
