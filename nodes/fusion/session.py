"""The fusion node's state, without sockets: passes of depth maps -> DEM files -> tiles.

A ``FusionSession`` takes ``depth_map`` and ``pass_complete`` contents (plain dicts and numpy
arrays) and writes the files of a run (``nodes/README.md``):

- ``dem/pel_dem_preview.tif`` (+ ``.png`` hillshade) while the ``preview`` pass grows
  (``preview_due`` tells when a throttled rewrite is wanted) and when it is complete;
- ``dem/pel_dem.tif`` with quality layers ``pel_dem_count.tif`` (heights per cell),
  ``pel_dem_mad.tif`` (median absolute deviation, m), ``pel_dem_filled.tif`` (1 = filled),
  ``pel_dem_edges.tif`` (footprint borders through the cell) and ``pel_dem.png`` when the
  final pass is complete: the median of its depth maps, refined on the frames they came
  from (``refine``: ``nodes.fusion.refine``; the quality layers are the median's);
- then the inclusion: ``tiles/*.tif`` and ``tiles/index.json``.

Each depth map is fused once per pass (deduplicated by ``pair_id``); a pass is complete when
the scheduler's ``pass_complete`` has announced ``n_items`` and that many distinct pairs are in,
or failed: a depth map refused or a depth file unreadable is recorded in
``<out>/failures/fusion.json`` (``nodes.lib.failures``) and, when it is one of the pairs the pass
announced (``pass_complete.json``), counts as done, so the pass completes without it.

Catching up after a respawn: ``ingest_files`` reads the depth files the matchers write before
publishing and the scheduler's pass announcements (``<out>/depth``, ``nodes.lib.depth_files``),
so that nothing sent while this node was down is lost (files older than ``since``, the run's
start, are an earlier run's into the same folder and ignored); ``record_inputs`` writes
``dem/pel_dem_inputs.json`` (per finished pass: the pair ids fused, in order, and how many came
from files), from which a restarted session also knows which passes are already done.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from nodes.fusion.dem import (
    DemGrid,
    FusedDem,
    FusionError,
    MedianAccumulator,
    hillshade,
    ortho_heights,
    write_png,
)
from nodes.fusion.refine import View, refine_fused
from nodes.lib.failures import FailureLog
from nodes.lib.geotiff import write_raster
from nodes.lib.run_folder import RunFolder, written_since
from nodes.runtime.atomic import write_text

INPUTS_FILE = "pel_dem_inputs.json"


@dataclass
class PassState:
    pass_id: str
    acc: MedianAccumulator
    seen: set = field(default_factory=set)
    expected: int | None = None
    dirty: bool = False
    done: bool = False
    last_write: float = 0.0
    write_s: float = 0.0  # how long the last preview took
    last_add: float = 0.0  # monotonic time of the last depth map or announcement
    fused: list = field(default_factory=list)  # pair ids in the order fused
    from_files: int = 0  # of those, read from depth files (caught up)
    path: str = ""  # the pass's DEM once finished
    failed: dict = field(default_factory=dict)  # pair id -> reason: refused or unreadable
    ids: set | None = None  # the pair ids announced (pass_complete.json), if known
    views: dict = field(default_factory=dict)  # frame id -> refine.View (the final pass's)

    def n_failed(self) -> int:
        """Failed pairs that count towards completion: those the pass announced."""
        return 0 if self.ids is None else sum(p in self.ids for p in self.failed)


def write_dem(
    out_dir: str | Path,
    stem: str,
    grid: DemGrid,
    fused: FusedDem,
    tags: dict | None = None,
    layers: bool = True,
    cog: bool = False,
) -> Path:
    """Write ``<stem>.tif`` (float32 heights, m, bin frame, nodata set; ``cog``: a Cloud
    Optimized GeoTIFF), its hillshade ``<stem>.png`` and, with ``layers``, the quality layers
    ``<stem>_{count,mad,filled,edges}``."""
    out = Path(out_dir)
    t = {
        "n_fused": fused.n_fused,
        "filled_fraction": f"{fused.filled.mean():.5f}",
        "units": "metres, bin frame",
        **(tags or {}),
    }
    path = write_raster(out / f"{stem}.tif", grid.raster(fused.height, t), cog=cog)
    if layers:
        write_raster(out / f"{stem}_count.tif", grid.raster(fused.count.astype(np.float32)))
        write_raster(out / f"{stem}_mad.tif", grid.raster(fused.mad))
        write_raster(out / f"{stem}_filled.tif", grid.raster(fused.filled.astype(np.float32)))
        write_raster(out / f"{stem}_edges.tif", grid.raster(fused.edges.astype(np.float32)))
    write_png(out / f"{stem}.png", hillshade(fused.height, grid.res, z_factor=2.0))
    return path


class FusionSession:
    """State of the fusion node; ``grid`` the DEM grid, ``out`` the run's folder."""

    def __init__(
        self,
        grid: DemGrid,
        out: str | Path,
        preview_pass: str = "preview",
        final_pass: str = "refined",
        preview_period_s: float = 5.0,
        include=None,
        log: logging.Logger | None = None,
        max_edge_cells: float = 5.0,
        since: float | None = None,
        refine: dict | None = None,
    ):
        self.grid = grid
        self.out = Path(out)
        self.run = RunFolder(out)
        self.preview_pass, self.final_pass = preview_pass, final_pass
        self.preview_period_s = preview_period_s
        self.include = include  # callable(dem Raster) -> index path, or None
        self.log = log or logging.getLogger("fusion")
        self.max_edge_cells = max_edge_cells
        self.passes: dict[str, PassState] = {}
        self.finished: dict[str, FusedDem] = {}
        self.index_path: Path | None = None
        self.include_error = ""  # why the inclusion failed, if it did
        self.failures = FailureLog(self.out, "fusion")
        # files of an earlier run into the same folder are older than this (epoch s): ignored
        self.since = since
        # refine_heights' settings for the final DEM, None: the median as it is
        self.refine = refine
        self._resume()

    def _pass(self, pass_id: str) -> PassState:
        st = self.passes.get(pass_id)
        if st is None:
            st = self.passes[pass_id] = PassState(pass_id, MedianAccumulator(self.grid))
        return st

    def add_depth(self, fields: dict, arrays: dict, from_file: bool = False) -> str | None:
        """Fuse one depth map; returns its pass id when this completed the pass, else None.
        A repeated ``pair_id`` or a map of a finished pass is ignored."""
        pass_id, pair_id = str(fields.get("pass_id", "")), str(fields.get("pair_id", ""))
        if not pair_id:
            raise FusionError("depth_map without pair_id")
        st = self._pass(pass_id)
        if st.done or pair_id in st.seen:
            self.log.debug("ignored repeated depth map %s of pass %s", pair_id, pass_id)
            return None
        try:
            r0, c0, win = ortho_heights(
                arrays["depth"],
                arrays["K"],
                arrays["R"],
                arrays["C"],
                self.grid,
                arrays.get("valid"),
                self.max_edge_cells,
            )
        except (FusionError, KeyError) as e:
            why = (
                f"depth map {pair_id} of pass {pass_id} refused: "
                f"{e if isinstance(e, FusionError) else f'no array {e}'}"
            )
            self.log.error("%s", why)
            return self.fail(pass_id, pair_id, why)
        if pair_id in st.failed:  # an unreadable file, then the map came after all
            del st.failed[pair_id]
            self.failures.remove(pass_id, pair_id)
        st.acc.add_window(r0, c0, win)
        if pass_id == self.final_pass and self.refine is not None:
            self._keep_views(st, fields, arrays)
        st.seen.add(pair_id)
        st.fused.append(pair_id)
        st.from_files += bool(from_file)
        st.dirty = True
        st.last_add = time.monotonic()
        return self._maybe_complete(st)

    def _keep_views(self, st: PassState, fields: dict, arrays: dict) -> None:
        """The depth map's two frames, for the refinement (maps of before they came: none)."""
        if "left" not in arrays:
            return
        for side, frame_id in (("left", fields.get("frame_id")), ("right", fields.get("right_id"))):
            if frame_id and frame_id not in st.views:
                # copies: a received array may hold its sender's shared-memory segment
                st.views[frame_id] = View(
                    np.array(arrays[side]),
                    np.array(arrays["frame_K"]),
                    np.array(arrays["frame_dist"]),
                    np.array(arrays[f"R_{side}"]),
                    np.array(arrays[f"C_{side}"]),
                )

    def _refined(self, st: PassState, fused: FusedDem) -> FusedDem:
        """``fused`` with its heights refined on the pass's frames (``nodes.fusion.refine``):
        the precision-weighted mean of the median and the refined height."""
        if self.refine is None:
            return fused
        if len(st.views) < 2:
            self.log.warning(
                "final DEM not refined: %d frame(s) came with its depth maps", len(st.views)
            )
            return fused
        t0 = time.monotonic()
        try:
            ref = refine_fused(fused, self.grid, list(st.views.values()), **self.refine)
        except ValueError as e:
            self.log.error("final DEM not refined: %s", e)
            return fused
        moved = np.isfinite(ref.sigma)
        change = np.abs(ref.height - fused.height)[moved]
        self.log.info(
            "refined on %d frames (%d pass(es)) in %.1f s: %.1f %% of the cells, median change "
            "%.2f mm",
            len(st.views),
            self.refine.get("passes", 1),
            time.monotonic() - t0,
            100 * moved.mean(),
            1e3 * float(np.median(change)) if change.size else 0.0,
        )
        return replace(fused, height=ref.height)

    def pass_complete(self, fields: dict) -> str | None:
        """Record the announced size of a pass; returns its id when it is now complete."""
        st = self._pass(str(fields["pass_id"]))
        if st.done:
            return None
        st.expected = int(fields["n_items"])
        st.last_add = time.monotonic()
        if st.ids is None:
            from nodes.lib import depth_files as df

            ann = self.run.depth / st.pass_id / df.PASS_FILE
            try:
                if ann.is_file() and self._current(ann):
                    st.ids = set(df.read_pass_complete(ann).get("pair_ids", [])) or None
            except df.DepthFileError as e:
                self.log.error("%s", e)
        return self._maybe_complete(st)

    def fail(self, pass_id: str, pair_id: str, reason: str) -> str | None:
        """Record a depth map that cannot be fused; returns the pass id when the pass is now
        complete (the pair was announced and everything else is in)."""
        st = self._pass(pass_id)
        if st.done or pair_id in st.seen or pair_id in st.failed:
            return None
        st.failed[pair_id] = reason
        try:
            self.failures.add(pass_id, pair_id, reason)
        except OSError as e:
            self.log.error("%s", e)
        return self._maybe_complete(st)

    def give_up_missing(self, pass_id: str, reason: str) -> int:
        """The announced pairs of ``pass_id`` neither fused nor failed, recorded as failed with
        ``reason`` (all of them when the pass's pair ids are known, else one record of the
        count); returns how many are missing."""
        st = self._pass(pass_id)
        missing = (st.expected or 0) - len(st.seen) - st.n_failed()
        if missing <= 0:
            return 0
        if st.ids is not None:
            for pid in sorted(st.ids - st.seen - set(st.failed)):
                self.fail(pass_id, pid, reason)
        else:
            self.failures.add(pass_id, f"{missing} of {st.expected} depth maps", reason)
        return missing

    def failed(self, pass_id: str) -> list[dict]:
        """The failure records of the pairs of ``pass_id`` that count (see ``n_failed``)."""
        st = self._pass(pass_id)
        return [
            r for r in self.failures.of_pass(pass_id) if st.ids is not None and r["item"] in st.ids
        ]

    def stale(self, timeout_s: float, now: float | None = None) -> list[str]:
        """Announced passes still short of depth maps with nothing new for ``timeout_s``:
        finish them with what came (a matcher that never answered must not hold the DEM)."""
        now = time.monotonic() if now is None else now
        return [
            st.pass_id
            for st in self.passes.values()
            if not st.done
            and st.expected is not None
            and len(st.seen) + st.n_failed() < st.expected
            and now - st.last_add > timeout_s
        ]

    def _maybe_complete(self, st: PassState) -> str | None:
        if st.done or st.expected is None or len(st.seen) + st.n_failed() < st.expected:
            return None
        return st.pass_id

    def preview_due(self, now: float | None = None) -> bool:
        st = self.passes.get(self.preview_pass)
        now = time.monotonic() if now is None else now
        # a full scan's preview takes seconds to reduce: keep it below ~25 % of the time
        period = max(self.preview_period_s, 3.0 * st.write_s) if st else 0.0
        return bool(st and st.dirty and not st.done and now - st.last_write >= period)

    def write_preview(self) -> tuple[Path, FusedDem]:
        """Fuse what the preview pass has so far and write ``dem/pel_dem_preview``."""
        st = self._pass(self.preview_pass)
        t0 = time.monotonic()
        fused = st.acc.fused(enclosed_only=not st.done)
        path = write_dem(
            self.run.dem,
            "pel_dem_preview",
            self.grid,
            fused,
            {"pass_id": st.pass_id, "n_expected": st.expected or -1},
            layers=st.done,
        )
        st.dirty, st.last_write = False, time.monotonic()
        st.write_s = st.last_write - t0
        return path, fused

    def finish(self, pass_id: str) -> tuple[Path, FusedDem]:
        """Write the complete pass's DEM (the final one runs the inclusion too)."""
        st = self._pass(pass_id)
        st.done = True
        if pass_id == self.preview_pass:
            path, fused = self.write_preview()
        else:
            fused = st.acc.fused()
            tags = {"pass_id": pass_id, "n_expected": st.expected or -1}
            if pass_id == self.final_pass:
                refined = self._refined(st, fused)
                # the frames it was refined on (0: the median as it is)
                tags["refined_on_frames"] = len(st.views) if refined is not fused else 0
                if refined is not fused and self.refine is not None:
                    tags["refine_passes"] = self.refine.get("passes", 1)
                fused, st.views = refined, {}
            stem = "pel_dem" if pass_id == self.final_pass else f"pel_dem_{pass_id}"
            # a product (not rewritten while it grows, as the preview is): a COG for GIS tools
            path = write_dem(self.run.dem, stem, self.grid, fused, tags, cog=True)
            if pass_id == self.final_pass and self.include is not None:
                try:
                    self.index_path = Path(self.include(self.grid.raster(fused.height)))
                except (ValueError, OSError) as e:
                    # the DEM is written; a bad base or site must not lose it
                    self.include_error = f"{type(e).__name__}: {e}"
                    self.log.error("inclusion failed, no tiles: %s", e)
        self.finished[pass_id] = fused
        st.path = str(path)
        # the pairs are no longer needed; keep the seen ids for deduplication
        st.acc = MedianAccumulator(DemGrid(0, 1, 1, 1, 1))
        self.log.info(
            "pass %s complete: %d depth maps, %.2f %% filled -> %s",
            pass_id,
            fused.n_fused,
            100 * fused.filled.mean(),
            path,
        )
        return path, fused

    def _current(self, path: Path) -> bool:
        return self.since is None or written_since(path, self.since)

    def ingest_files(self, everything: bool = True) -> list[str]:
        """Catch up from ``<out>/depth``: the pass announcements, and the depth files not yet
        fused (with ``everything`` False only those of announced passes still short of maps,
        the cheap periodic sweep; at start, all of them). Returns the passes now complete.
        An unreadable file is logged and recorded as failed (``fail``), not read again."""
        from nodes.lib import depth_files as df

        done = []
        for pdir in df.pass_dirs(self.out):
            st = self.passes.get(pdir.name)
            if st is not None and st.done:
                continue
            ann = pdir / df.PASS_FILE
            if (st is None or st.expected is None) and ann.is_file() and self._current(ann):
                try:
                    d = df.read_pass_complete(ann)
                    self._pass(pdir.name).ids = set(d.get("pair_ids", [])) or None
                    if self.pass_complete({"pass_id": pdir.name, "n_items": d["n_items"]}):
                        done.append(pdir.name)
                        continue
                except df.DepthFileError as e:
                    self.log.error("%s", e)
                st = self.passes.get(pdir.name)
            if not everything and (st is None or st.expected is None):
                continue
            seen = st.seen if st is not None else set()
            failed = st.failed if st is not None else {}
            for pair, path in df.pair_files(pdir).items():
                if pair in seen or pair in failed or not self._current(path):
                    continue
                try:
                    fields, arrays = df.read_depth_file(path)
                    fields = {**fields, "pass_id": pdir.name}
                    if self.add_depth(fields, arrays, from_file=True):
                        done.append(pdir.name)
                        break
                except (ValueError, KeyError) as e:
                    self.log.error("depth file %s skipped: %s", path, e)
                    if self.fail(pdir.name, pair, str(e)):
                        done.append(pdir.name)
                        break
                st = self.passes.get(pdir.name)
                seen = st.seen if st is not None else seen
                failed = st.failed if st is not None else failed
        return done

    def record_inputs(self, pass_id: str) -> Path:
        """Add the finished ``pass_id`` to ``dem/pel_dem_inputs.json`` (after its outputs are
        all out: a pass recorded there is not redone by a restarted session)."""
        path = self.run.dem / INPUTS_FILE
        rec = self._read_inputs()
        st = self._pass(pass_id)
        rec[pass_id] = {
            "pair_ids": st.fused,
            "n_fused": len(st.fused),
            "n_expected": st.expected if st.expected is not None else -1,
            "from_files": st.from_files,
            "dem": st.path,
        }
        try:
            write_text(path, json.dumps({"passes": rec}, indent=1))
        except OSError as e:
            raise OSError(e.errno, f"could not write {path}: {e.strerror or e}") from e
        return path

    def _read_inputs(self) -> dict:
        path = self.run.dem / INPUTS_FILE
        if not path.is_file() or not self._current(path):
            return {}
        try:
            return dict(json.loads(path.read_text())["passes"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            self.log.error("%s unreadable, passes will be redone: %s", path, e)
            return {}

    def _resume(self) -> None:
        """Passes a previous session finished (recorded, DEM still there) stay done."""
        for pass_id, r in self._read_inputs().items():
            if r.get("dem") and Path(r["dem"]).is_file():
                st = self._pass(pass_id)
                st.done, st.expected, st.path = True, int(r["n_expected"]), r["dem"]
                st.fused = list(r["pair_ids"])
                st.seen, st.from_files = set(st.fused), int(r.get("from_files", 0))
                st.acc = MedianAccumulator(DemGrid(0, 1, 1, 1, 1))
                self.log.info(
                    "pass %s already fused (%d depth maps) -> %s", pass_id, len(st.fused), st.path
                )

    def progress(self, pass_id: str) -> tuple[int, int]:
        st = self._pass(pass_id)
        return len(st.seen), st.expected if st.expected is not None else -1
