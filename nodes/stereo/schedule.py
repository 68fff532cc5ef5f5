"""The pair scheduler's bookkeeping, without sockets (the node is ``nodes.stereo.scheduler``).

Frames and poses come in any order. A ``preview`` job is made as soon as both frames of an
along-track pair (``nodes.stereo.pairs``) and their preview poses are known; when the refined
poses are complete, the ``refined`` pass makes a job of every pair again. Each job is tracked
until its depth map comes back and re-sent (``attempt`` + 1) when not answered within the
timeout, since a replica may die with it; pair ids are stable, so a depth map that arrives
twice is dropped downstream. A replica may answer with a failure instead: one that would
repeat (bad input, ``retry`` False) fails the job at once, another one (and a timeout) is
re-sent until the job has had ``max_attempts`` attempts, then it fails. A pass is complete
when its size is known (the pass is closed: the scan is done, or the refined pass was made in
one go) and every job of it is answered or failed; it is announced with its answered jobs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from nodes.stereo.pairs import along_track_pairs, pair_id, pairs_with

PREVIEW, REFINED = "preview", "refined"


@dataclass
class Job:
    pass_id: str
    pair_id: str
    left_id: str
    right_id: str
    camera: str
    attempt: int = 0
    sent_at: float = -1.0  # monotonic seconds; -1 not yet sent


@dataclass
class PassState:
    jobs: dict[str, Job] = field(default_factory=dict)  # pair_id -> job
    answered: set[str] = field(default_factory=set)
    failed: dict[str, dict] = field(default_factory=dict)  # pair_id -> {reason, attempts}
    closed: bool = False
    announced: bool = False


class PairScheduler:
    """Frames, poses and answers in; jobs to send and passes complete out.

    ``add_frame``/``add_pose``/``close_pass`` return the new jobs (to send now); ``answered``
    records a depth map; ``failed`` a replica's failure (returns the job to send again, if
    any); ``due(now, timeout)`` lists the jobs to send again and those given up; ``completed()``
    the passes to announce (each once) as (pass_id, n_items answered). No job is sent more
    than ``max_attempts`` times.
    """

    def __init__(self, reach: int = 2, max_attempts: int = 3):
        if max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1, got {max_attempts}")
        self.reach = reach
        self.max_attempts = max_attempts
        self.frames: dict[str, dict] = {}  # frame_id -> {station, camera, gray}
        self.poses: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {PREVIEW: {}, REFINED: {}}
        self.by_camera: dict[str, dict[int, str]] = {}  # camera -> station -> frame_id
        self.passes: dict[str, PassState] = {}
        self.expect: dict[str, int] = {}  # quality -> frames announced

    # -- inputs ------------------------------------------------------------------------------
    def add_frame(self, frame_id: str, station: int, camera: str, gray: np.ndarray) -> list[Job]:
        self.frames[frame_id] = {"station": int(station), "camera": camera, "gray": gray}
        self.by_camera.setdefault(camera, {})[int(station)] = frame_id
        return self._new_preview_jobs(frame_id) + self._advance()

    def add_pose(self, frame_id: str, quality: str, R: np.ndarray, C: np.ndarray) -> list[Job]:
        if quality not in self.poses:
            raise ValueError(f"pose quality must be {PREVIEW!r} or {REFINED!r}, got {quality!r}")
        self.poses[quality][frame_id] = (np.asarray(R, np.float64), np.asarray(C, np.float64))
        return (self._new_preview_jobs(frame_id) if quality == PREVIEW else []) + self._advance()

    def close_pass(self, quality: str, n_frames: int | None = None) -> list[Job]:
        """The orientation has announced ``poses_complete`` of ``quality`` for ``n_frames``
        frames: once that many frames have their image and such a pose here (the topics of
        frames and poses are not ordered with each other), the preview pass takes no more
        jobs, and the refined pass is made whole. Returns the new jobs."""
        if quality not in self.poses:
            raise ValueError(f"pose quality must be {PREVIEW!r} or {REFINED!r}, got {quality!r}")
        self.expect[quality] = 0 if n_frames is None else int(n_frames)
        return self._advance()

    def answered(self, pass_id: str, pid: str) -> bool:
        """A depth map of ``pid`` in ``pass_id`` came back; False if it was not outstanding."""
        st = self.passes.get(pass_id)
        if st is None or pid not in st.jobs or pid in st.answered:
            return False
        if pid in st.failed:
            if st.announced:  # too late: the pass went out without it
                return False
            del st.failed[pid]  # a late answer to a job given up: taken after all
        st.answered.add(pid)
        return True

    def failed(
        self, pass_id: str, pid: str, reason: str, retry: bool, attempts: int
    ) -> tuple[str, Job | dict | None]:
        """A replica could not do attempt ``attempts`` (1 = the first) of ``pid``. Returns
        ``("resend", job)`` (attempt raised), ``("failed", record)`` when the job is given up
        now (``{"reason", "attempts"}``), or ``("ignored", None)`` (not outstanding, or an
        older attempt whose retry is already on its way)."""
        st = self.passes.get(pass_id)
        if st is None or pid not in st.jobs or pid in st.answered or pid in st.failed:
            return "ignored", None
        job = st.jobs[pid]
        if retry and attempts < job.attempt + 1:
            return "ignored", None
        if retry and job.attempt + 1 < self.max_attempts:
            job.attempt += 1
            return "resend", job
        rec = st.failed[pid] = {"reason": reason, "attempts": job.attempt + 1}
        return "failed", rec

    # -- outputs -----------------------------------------------------------------------------
    def due(self, now: float, timeout: float) -> tuple[list[Job], list[Job]]:
        """Jobs sent more than ``timeout`` seconds ago and not answered: (to send again,
        attempt raised; given up after ``max_attempts``, now failed)."""
        again, given_up = [], []
        for st in self.passes.values():
            for pid, job in st.jobs.items():
                if (
                    pid in st.answered
                    or pid in st.failed
                    or job.sent_at < 0
                    or now - job.sent_at <= timeout
                ):
                    continue
                if job.attempt + 1 < self.max_attempts:
                    job.attempt += 1
                    again.append(job)
                else:
                    st.failed[pid] = {
                        "reason": f"no answer within {timeout:g} s, {job.attempt + 1} attempt(s)",
                        "attempts": job.attempt + 1,
                    }
                    given_up.append(job)
        return again, given_up

    def is_answered(self, job: Job) -> bool:
        """Answered or given up: nothing more to send for it."""
        st = self.passes.get(job.pass_id)
        return st is not None and (job.pair_id in st.answered or job.pair_id in st.failed)

    def completed(self) -> list[tuple[str, int]]:
        out = []
        for pass_id, st in self.passes.items():
            if st.closed and not st.announced and len(st.answered) + len(st.failed) == len(st.jobs):
                st.announced = True
                out.append((pass_id, len(st.answered)))
        return out

    def outstanding(self) -> int:
        return sum(len(st.jobs) - len(st.answered) - len(st.failed) for st in self.passes.values())

    def waiting_for(self) -> list[Job]:
        """The jobs neither answered nor given up, over every pass."""
        return [
            j
            for st in self.passes.values()
            for pid, j in st.jobs.items()
            if pid not in st.answered and pid not in st.failed
        ]

    def pair_arrays(self, job: Job) -> dict:
        """The images and poses of ``job`` (the stereo_pair arrays other than K and dist)."""
        quality = REFINED if job.pass_id == REFINED else PREVIEW
        Rl, Cl = self.poses[quality][job.left_id]
        Rr, Cr = self.poses[quality][job.right_id]
        return {
            "left": self.frames[job.left_id]["gray"],
            "right": self.frames[job.right_id]["gray"],
            "R_left": Rl,
            "C_left": Cl,
            "R_right": Rr,
            "C_right": Cr,
        }

    # -- inside ------------------------------------------------------------------------------
    def _advance(self) -> list[Job]:
        """Close the passes whose announced frames are all here; the refined jobs then."""
        new = []
        for quality in (PREVIEW, REFINED):
            n = self.expect.get(quality)
            st = self._pass(quality)
            if n is None or st.closed:
                continue
            if sum(1 for f in self.frames if f in self.poses[quality]) < n:
                continue
            if quality == REFINED:
                for cam, stations in self.by_camera.items():
                    for a, b in along_track_pairs(stations, self.reach):
                        job = self._job(REFINED, cam, stations[a], stations[b])
                        if job is not None:
                            new.append(job)
            st.closed = True
        return new

    def _pass(self, pass_id: str) -> PassState:
        return self.passes.setdefault(pass_id, PassState())

    def _job(self, pass_id: str, camera: str, left_id: str, right_id: str) -> Job | None:
        st = self._pass(pass_id)
        quality = REFINED if pass_id == REFINED else PREVIEW
        if left_id not in self.poses[quality] or right_id not in self.poses[quality]:
            return None
        pid = pair_id(camera, self.frames[left_id]["station"], self.frames[right_id]["station"])
        if pid in st.jobs:
            return None
        job = st.jobs[pid] = Job(pass_id, pid, left_id, right_id, camera)
        return job

    def _new_preview_jobs(self, frame_id: str) -> list[Job]:
        f = self.frames.get(frame_id)
        if f is None or frame_id not in self.poses[PREVIEW] or self._pass(PREVIEW).closed:
            return []
        stations = self.by_camera[f["camera"]]
        new = []
        for a, b in pairs_with(f["station"], stations, self.reach):
            job = self._job(PREVIEW, f["camera"], stations[a], stations[b])
            if job is not None:
                new.append(job)
        return new
