"""Benchmark of the lander camera (issue #8): speed, memory, HIL latency, the fig. 6 strip.

    .venv/bin/python tests/bench/bench_lander.py [--site-m 2000] [--frames 12] [--hil 40]
        [--baseline DIR] [--only-hil] [--only-strip] [--busy 1]

DIR: a checkout of an earlier revision (``git worktree add /tmp/lander_base <rev>``, or
``git archive <rev>`` unpacked with a REVISION file); ``--busy``: other busy processes
while the HIL tables are measured (the target's "one other busy process").

Tile set: the LOLA Kepler DEM (48 m) + a 4 km 10 m base + a ``--site-m`` site at 0.3 m
(2000 m: 6667 x 6667 samples, the 2 km tile of the issue), built once into
out/bench/lander_tiles_<site>. Prints tables; writes out/bench/lander_strip.png (frames from
20 km to touchdown with and without the site, like the paper's fig. 6; ``--only-strip``:
only that).

Reference: open3d's RaycastingScene (Embree BVH) on a triangle mesh of the site tile,
primary rays only and primary + shadow rays, for the same camera; the ratio is printed.
With ``--baseline``, the renderer of that checkout and this one render the same descent
poses in two worker processes, taking turns pose by pose (the same machine load for both),
and the table compares them.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import IO

ROOT = Path(__file__).resolve().parents[2]
# a worker of --baseline imports the renderer of another checkout
sys.path.insert(0, os.environ.get("_BENCH_LANDER_ROOT", str(ROOT)))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from nodes.lander_camera.camera import PinholeCamera  # noqa: E402
from nodes.lander_camera.descent import strip  # noqa: E402
from nodes.lander_camera.render import Renderer  # noqa: E402
from nodes.lander_camera.scene import load_scene  # noqa: E402
from nodes.lander_camera.testset import make_tileset  # noqa: E402
from nodes.lander_camera.trajectory import descent  # noqa: E402
from nodes.runtime.sched import set_nice  # noqa: E402

OUT = ROOT / "out" / "bench"
SUN = (120.0, 20.0)  # azimuth, elevation (deg): Kepler is at 8 N, not at the pole


def tileset(site_m: float) -> Path:
    d = OUT / f"lander_tiles_{int(site_m)}"
    idx = d / "index.json"
    if not idx.is_file():
        t = time.perf_counter()
        make_tileset(d, "kepler", site_size_m=site_m)
        print(f"built the tile set {d} in {time.perf_counter() - t:.1f} s")
    return idx


def memory_child(idx: str, size: int) -> None:
    """In a fresh process: load everything, render a frame, report the peak RSS."""
    t = time.perf_counter()
    s = load_scene(idx, *SUN)
    load_s = time.perf_counter() - t
    r = Renderer(s, PinholeCamera.from_fov(size, size, 50.0))
    site = np.array([s.site["x"], s.site["y"], float(s.height(s.site["x"], s.site["y"]))])
    p = descent(site, 3)[1]
    r.render(p.R, p.C, p.t)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(
        json.dumps(
            {
                "peak_rss": peak,
                "scene_bytes": s.nbytes,
                "load_s": load_s,
                "layers": [[L.name, L.res, list(L.height.shape)] for L in s.layers],
            }
        )
    )


def percentile_table(rows: list[tuple], head: tuple) -> None:
    w = [max(len(str(x)) for x in col) for col in zip(head, *rows, strict=True)]
    print("  ".join(str(h).ljust(n) for h, n in zip(head, w, strict=True)))
    for r in rows:
        print("  ".join(str(x).ljust(n) for x, n in zip(r, w, strict=True)))


def site_mesh(s, max_side: int):
    """open3d triangle mesh of the site layer (level 0), decimated to <= max_side samples."""
    import open3d as o3d

    i = [k for k, L in enumerate(s.layers) if L.priority == max(M.priority for M in s.layers)][0]
    L = s.layers[i]
    h = s.level_view(s.hflat, i, 0)
    step = max(1, int(np.ceil(max(h.shape) / max_side)))
    h = h[::step, ::step]
    rows, cols = h.shape
    X = L.x0 + np.arange(cols) * L.res * step
    Y = L.y0 - np.arange(rows) * L.res * step
    xx, yy = np.meshgrid(X, Y)
    V = np.stack([xx.ravel(), yy.ravel(), h.ravel()], 1).astype(np.float32)
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    a = (r * cols + c).ravel()
    F = np.concatenate(
        [np.stack([a, a + cols, a + 1], 1), np.stack([a + 1, a + cols, a + cols + 1], 1)]
    )
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(V)
    mesh.triangle.indices = o3d.core.Tensor(F.astype(np.uint32))
    return mesh, step, len(F)


def bench_open3d(s, cam, pose, ours_s: float) -> None:
    import open3d as o3d

    mesh, step, n_tri = site_mesh(s, 2000)
    t = time.perf_counter()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    scene.cast_rays(o3d.core.Tensor(np.zeros((1, 6), np.float32)))  # builds the BVH
    build_s = time.perf_counter() - t
    d = cam.rays().reshape(-1, 3).astype(np.float64) @ pose.R
    o = np.broadcast_to(pose.C, d.shape)
    rays = o3d.core.Tensor(np.concatenate([o, d], 1).astype(np.float32))
    scene.cast_rays(rays)  # warm-up
    t = time.perf_counter()
    ans = scene.cast_rays(rays)
    prim = time.perf_counter() - t
    th = ans["t_hit"].numpy()
    hit = np.isfinite(th)
    P = (o + d * np.where(hit, th, 0)[:, None])[hit]
    sun = s.sun_vector
    srays = o3d.core.Tensor(
        np.concatenate([P + 0.05 * sun, np.broadcast_to(sun, P.shape)], 1).astype(np.float32)
    )
    t = time.perf_counter()
    scene.test_occlusions(srays)
    shadow = time.perf_counter() - t
    full_tri = 2 * (s.layers[0].height.shape[0] - 1) * (s.layers[0].height.shape[1] - 1)
    print(
        f"\nreference: open3d RaycastingScene, site tile meshed every {step} samples "
        f"({n_tri / 1e6:.1f} M triangles, BVH build {build_s:.1f} s; the full 0.3 m tile "
        f"would be {full_tri / 1e6:.0f} M)"
    )
    percentile_table(
        [
            (
                "open3d primary rays (site mesh only)",
                f"{prim * 1e3:.0f}",
                f"{1 / prim:.2f}",
                f"{ours_s / prim:.2f}",
            ),
            (
                "open3d primary + shadow rays",
                f"{(prim + shadow) * 1e3:.0f}",
                f"{1 / (prim + shadow):.2f}",
                f"{ours_s / (prim + shadow):.2f}",
            ),
            (
                "ours (all layers, shadows, photometry, noise)",
                f"{ours_s * 1e3:.0f}",
                f"{1 / ours_s:.2f}",
                "1.00",
            ),
        ],
        ("renderer, same 1024x1024 pose", "ms/frame", "fps", "ours/ref time"),
    )


def render_worker(idx: str, size: int, n: int) -> None:
    """In a fresh process (maybe another checkout's renderer): render descent pose k for
    each k read from stdin, print {"wall", "cpu", "steps"} per pose."""
    s = load_scene(idx, *SUN)
    cam = PinholeCamera.from_fov(size, size, 50.0, (-0.02, 0.0, 0.0, 0.0, 0.0))
    r = Renderer(s, cam)
    site = np.array([s.site["x"], s.site["y"], float(s.height(s.site["x"], s.site["y"]))])
    poses = descent(site, n)
    r.render(poses[0].R, poses[0].C, poses[0].t)  # compilation, first touch
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        q = poses[int(line)]
        c0, t0 = time.process_time(), time.perf_counter()
        r.render(q.R, q.C, q.t)
        print(
            json.dumps(
                {
                    "wall": time.perf_counter() - t0,
                    "cpu": time.process_time() - c0,
                    "steps": float(r.steps.mean()),
                }
            ),
            flush=True,
        )


def _pipes(p: subprocess.Popen[str]) -> tuple[IO[str], IO[str]]:
    """(stdin, stdout) of a worker started with both piped."""
    assert p.stdin is not None and p.stdout is not None
    return p.stdin, p.stdout


def bench_baseline(idx: Path, base: Path, n: int, size: int, rounds: int = 2) -> None:
    """Interleaved timing of the renderer of checkout ``base`` (before) and this one (after)."""
    workers: dict[str, subprocess.Popen[str]] = {}
    for name, root in (("before", base), ("after", ROOT)):
        env = dict(
            os.environ,
            _BENCH_LANDER_WORKER=str(idx),
            _BENCH_LANDER_ROOT=str(root),
            PYTHONPATH=str(root),
        )
        workers[name] = subprocess.Popen(
            [sys.executable, __file__, "--size", str(size), "--hil", str(n)],
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
    try:
        for w in workers.values():
            assert json.loads(_pipes(w)[1].readline()).get("ready")
        res: dict[str, list[list[dict]]] = {k: [[] for _ in range(n)] for k in workers}
        for rnd in range(rounds):
            for k in range(n):
                order = ("before", "after") if (k + rnd) % 2 == 0 else ("after", "before")
                for name in order:
                    inp, out = _pipes(workers[name])
                    inp.write(f"{k}\n")
                    inp.flush()
                    res[name][k].append(json.loads(out.readline()))
    finally:
        for w in workers.values():
            _pipes(w)[0].close()
            w.wait(60)
    rev = subprocess.run(
        ["git", "-C", str(base), "log", "-1", "--format=%h %s"], capture_output=True, text=True
    ).stdout.strip()[:70]
    if not rev and (base / "REVISION").is_file():  # an exported tree (git archive)
        rev = (base / "REVISION").read_text().strip()[:70]
    site = json.loads(idx.read_text())["site"]
    poses = descent(np.array([site["x"], site["y"], site["z"]]), n)
    wall = {k: np.array([[x["wall"] for x in r] for r in v]) * 1e3 for k, v in res.items()}
    cpu = {k: np.array([[x["cpu"] for x in r] for r in v]) * 1e3 for k, v in res.items()}
    steps = {k: np.array([v[i][0]["steps"] for i in range(n)]) for k, v in res.items()}
    print(
        f"\nbefore ({base}: {rev}) and after (this checkout), {size}x{size}, the {n} HIL "
        f"descent poses, {rounds} rounds taking turns pose by pose (render incl. exposure, noise)"
    )
    rows = []
    for i in range(0, n, max(1, n // 10)):
        rows.append(
            (
                f"{poses[i].altitude_m:8.0f}",
                f"{wall['before'][i].min():.0f}",
                f"{wall['after'][i].min():.0f}",
                f"{cpu['before'][i].min():.0f}",
                f"{cpu['after'][i].min():.0f}",
                f"{steps['before'][i]:.1f}",
                f"{steps['after'][i]:.1f}",
            )
        )
    percentile_table(
        rows,
        (
            "altitude m",
            "before ms",
            "after ms",
            "before cpu ms",
            "after cpu ms",
            "before steps/ray",
            "after steps/ray",
        ),
    )
    totals = []
    for name in ("before", "after"):
        wv = wall[name].ravel()
        totals.append(
            (
                name,
                f"{np.percentile(wv, 50):.0f}",
                f"{np.percentile(wv, 99):.0f}",
                f"{wv.max():.0f}",
                f"{1e3 / wv.mean():.2f}",
                f"{cpu[name].mean():.0f}",
            )
        )
    percentile_table(totals, ("all renders", "p50 ms", "p99 ms", "max ms", "fps", "mean cpu ms"))
    print(
        f"after / before: mean wall {wall['after'].mean() / wall['before'].mean():.2f}, "
        f"mean cpu {cpu['after'].mean() / cpu['before'].mean():.2f}, "
        f"p99 wall {np.percentile(wall['after'], 99) / np.percentile(wall['before'], 99):.2f}"
    )


def hil_scheduling() -> tuple[int, int, dict]:
    """(nice, SCHED_FIFO priority, environment) launch/hil.toml gives the lander camera node."""
    import tomllib

    doc = tomllib.loads((ROOT / "launch" / "hil.toml").read_text())
    node = next(n for n in doc["node"] if n["name"] == "lander_camera")
    return int(node.get("nice", 0)), int(doc["args"].get("realtime", 0)), node.get("env", {})


def bench_hil_scheduling(idx: Path, n: int, size: int, busy: int) -> None:
    """The HIL tables at the default scheduling, at hil.toml's nice alone, and as hil.toml
    runs the node (its nice, each render after the first at SCHED_FIFO, its environment),
    in one run."""
    nice, rt, env = hil_scheduling()
    p99 = {"nice 0": bench_hil(idx, n, size, busy=busy)}
    if os.geteuid() != 0:
        print("(not root: the raised priorities of hil.toml are not measured)")
        return
    if nice:
        p99[f"nice {nice}"] = bench_hil(idx, n, size, nice, busy=busy)
    if rt:
        p99["as hil.toml"] = bench_hil(idx, n, size, nice, rt, busy, env)
    print("\nrequest -> image p99 over the service / over the open protocol, each / nice 0's:")
    base = p99["nice 0"]
    for k, (a, b) in p99.items():
        print(f"  {k:32s} {a:5.0f} / {b:5.0f} ms   x{a / base[0]:.2f} / x{b / base[1]:.2f}")


def bench_hil(
    idx: Path,
    n: int,
    size: int,
    nice: int = 0,
    realtime: int = 0,
    busy: int = 0,
    node_env: dict | None = None,
) -> tuple[float, float]:
    """Request -> image over the regolab service and over the open protocol (PROTOCOL.md,
    ZeroMQ REQ + msgpack on hil_endpoint), taking turns request by request (the same load);
    ``realtime``: the node's ``realtime_priority``; ``busy``: that many other busy processes
    (a spinning loop each, nice 0) meanwhile; ``node_env``: the node's environment on top of
    this one's. Returns the two p99s (ms)."""
    import socket

    from nodes.lander_camera.hil import HilClient

    run = OUT / "lander_hil_run"
    env = dict(os.environ, PYTHONPATH=str(ROOT), **(node_env or {}))
    for k in ("REGOLAB_RUN_DIR", "REGOLAB_PARENT_PID", "REGOLAB_LAUNCHED"):
        env.pop(k, None)
    with socket.socket() as so:
        so.bind(("127.0.0.1", 0))
        endpoint = f"tcp://127.0.0.1:{so.getsockname()[1]}"
    params = {
        "index": str(idx),
        "mode": "hil",
        "width": size,
        "height": size,
        "sun_az_deg": SUN[0],
        "sun_el_deg": SUN[1],
        "exit_when_done": False,
        "hil_endpoint": endpoint,
        "realtime_priority": realtime,
    }
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "nodes.lander_camera",
            "--run-dir",
            str(run),
            "--params-json",
            json.dumps(params),
            "--output",
            "images=lander/images",
            "--policy",
            "lander/images=latest",
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        # the stated nice even when this bench runs niced (root may lower it back to 0)
        preexec_fn=lambda: set_nice(nice),
    )
    spinners = [
        subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=lambda: set_nice(0))
        for _ in range(busy)
    ]
    try:
        client = HilClient(run)
        opn = HilClient(endpoint)
        s_site = json.loads(idx.read_text())["site"]
        site = np.array([s_site["x"], s_site["y"], s_site["z"]])
        poses = descent(site, n)
        client.request(poses[0].t, poses[0].R, poses[0].C, timeout=600)  # loading, compiling
        lat: list[float] = []
        render: list[float] = []
        alt: list[float] = []
        lat_o: list[float] = []
        render_o: list[float] = []
        for rnd in range(2):  # the descent twice: 2 n requests
            for q in poses:
                for c, lt, rd in ((client, lat, render), (opn, lat_o, render_o))[
                    :: 1 if rnd == 0 else -1
                ]:
                    t = time.perf_counter()
                    rep = c.request(q.t, q.R, q.C, timeout=60)
                    lt.append(time.perf_counter() - t)
                    rd.append(rep["render_s"])
                alt.append(q.altitude_m)
        client.close()
        opn.close()
    finally:
        p.terminate()
        p.wait(30)
        for sp in spinners:
            sp.kill()
            sp.wait(10)
    lat_ms, render_ms = np.array(lat) * 1e3, np.array(render) * 1e3
    over = lat_ms - render_ms
    lat_o_ms, render_o_ms = np.array(lat_o) * 1e3, np.array(render_o) * 1e3
    over_o = lat_o_ms - render_o_ms
    print(
        f"\nHIL over the service API ({2 * n} requests: the descent's {n} poses twice, "
        f"{size}x{size}, image + range in the reply; node at nice {nice}"
        f"{f', each render after the first at SCHED_FIFO {realtime}' if realtime else ''}"
        f"{''.join(f', {k}={v}' for k, v in (node_env or {}).items())}; {busy} other busy "
        f"process(es) of this bench; load average {os.getloadavg()[0]:.1f})"
    )
    percentile_table(
        [
            (
                "request -> image",
                f"{np.percentile(lat_ms, 50):.0f}",
                f"{np.percentile(lat_ms, 99):.0f}",
                f"{lat_ms.max():.0f}",
                f"{1e3 / lat_ms.mean():.2f}",
            ),
            (
                "  of which rendering",
                f"{np.percentile(render_ms, 50):.0f}",
                f"{np.percentile(render_ms, 99):.0f}",
                f"{render_ms.max():.0f}",
                "",
            ),
            (
                "  the rest (parse, pack, ipc, unpack)",
                f"{np.percentile(over, 50):.1f}",
                f"{np.percentile(over, 99):.1f}",
                f"{over.max():.1f}",
                "",
            ),
            (
                "open protocol (tcp, msgpack): request -> image",
                f"{np.percentile(lat_o_ms, 50):.0f}",
                f"{np.percentile(lat_o_ms, 99):.0f}",
                f"{lat_o_ms.max():.0f}",
                f"{1e3 / lat_o_ms.mean():.2f}",
            ),
            (
                "  the rest (parse, pack, tcp, unpack)",
                f"{np.percentile(over_o, 50):.1f}",
                f"{np.percentile(over_o, 99):.1f}",
                f"{over_o.max():.1f}",
                "",
            ),
        ],
        ("", "p50 ms", "p99 ms", "max ms", "requests/s"),
    )
    print(
        "open protocol / service, the same poses in turn: "
        f"p50 x{np.percentile(lat_o_ms, 50) / np.percentile(lat_ms, 50):.2f}, "
        f"p99 x{np.percentile(lat_o_ms, 99) / np.percentile(lat_ms, 99):.2f}; "
        "the rest beside rendering "
        f"{np.median(over_o):.1f} vs {np.median(over):.1f} ms"
    )
    slow = np.argsort(lat_ms)[::-1][:4]
    print(
        "slowest requests: "
        + "; ".join(
            f"{alt[i]:.0f} m: {lat_ms[i]:.0f} ms (render {render_ms[i]:.0f}, rest {over[i]:.1f})"
            for i in slow
        )
    )
    med = {a: np.median(render_ms[np.array(alt) == a]) for a in sorted(set(alt))}
    a_max = max(med, key=lambda k: med[k])
    print(f"slowest pose by its median render: {a_max:.0f} m altitude, {med[a_max]:.0f} ms")
    return float(np.percentile(lat_ms, 99)), float(np.percentile(lat_o_ms, 99))


DETAIL = {"size_m": 120.0, "factor": 4, "seed": 0}  # the README's detail_m=120


def fig6_strip(idx: Path, site: np.ndarray) -> Path:
    """The fig. 6 strip, 20 km to touchdown, with the site (and procedural detail at
    touchdown) and without it, heights smoothed below their quantisation step as the node
    renders them (``dequantise``): out/bench/lander_strip.png."""
    s1 = load_scene(idx, *SUN, dequantise=True, detail=DETAIL)
    s0 = load_scene(idx, *SUN, max_priority=1, dequantise=True)
    r1 = Renderer(s1, PinholeCamera.from_fov(512, 512, 50.0), exposure="auto")
    r0 = Renderer(s0, PinholeCamera.from_fov(512, 512, 50.0), exposure="auto")
    pick = descent(site, 9)[0::2]
    labs = [f"{q.altitude_m:.0f} m" for q in pick]
    strip_img = strip(
        [
            [r1.render(q.R, q.C, q.t).image for q in pick],
            [r0.render(q.R, q.C, q.t).image for q in pick],
        ],
        [
            [lab + " site + detail" for lab in labs],
            [lab + " base only" for lab in labs],
        ],
    )
    path = OUT / "lander_strip.png"
    cv2.imwrite(str(path), strip_img)
    print(
        f"\nstrip: {path} (top: with the 0.3 m site and {DETAIL['size_m']:g} m of detail at "
        "touchdown, bottom: without the site; heights dequantised)"
    )
    return path


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--site-m", type=float, default=2000.0)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--hil", type=int, default=40)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument(
        "--baseline",
        type=Path,
        default=None,
        help="checkout of an earlier revision to compare with, pose by pose",
    )
    ap.add_argument("--only-hil", action="store_true", help="only the HIL latency tables")
    ap.add_argument("--only-strip", action="store_true", help="only the fig. 6 strip")
    ap.add_argument(
        "--busy", type=int, default=1, help="other busy processes during the HIL tables"
    )
    a = ap.parse_args()
    if os.environ.get("_BENCH_LANDER_CHILD"):
        memory_child(os.environ["_BENCH_LANDER_CHILD"], a.size)
        return 0
    if os.environ.get("_BENCH_LANDER_WORKER"):
        render_worker(os.environ["_BENCH_LANDER_WORKER"], a.size, a.hil)
        return 0
    OUT.mkdir(parents=True, exist_ok=True)
    print(
        f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores "
        "(the machine is shared: wall-clock figures include the other users)"
    )
    idx = tileset(a.site_m)
    if a.only_strip:
        doc = json.loads(idx.read_text())["site"]
        fig6_strip(idx, np.array([doc["x"], doc["y"], doc["z"]]))
        return 0
    if a.only_hil:
        bench_hil_scheduling(idx, a.hil, a.size, a.busy)
        return 0
    # memory: a fresh process with the full tile set
    env = dict(os.environ, _BENCH_LANDER_CHILD=str(idx))
    out = subprocess.run(
        [sys.executable, __file__, "--size", str(a.size)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    mem = json.loads(out.stdout.strip().splitlines()[-1])
    layers = ", ".join(f"{n} {r:g} m {sh[0]}x{sh[1]}" for n, r, sh in mem["layers"])
    print(f"\nmemory, full tile set ({layers}):")
    percentile_table(
        [
            (
                "peak RSS (load + shadow maps + one frame)",
                f"{mem['peak_rss'] / 2**20:.0f}",
                f"{mem['peak_rss'] / 2**30:.2f}",
                "< 4 GiB" if mem["peak_rss"] < 4 * 2**30 else "OVER 4 GiB",
            ),
            (
                "pyramids held (heights, sun, max per LOD)",
                f"{mem['scene_bytes'] / 2**20:.0f}",
                f"{mem['scene_bytes'] / 2**30:.2f}",
                "",
            ),
        ],
        ("", "MiB", "GiB", "goal"),
    )
    print(f"scene load incl. horizon maps: {mem['load_s']:.1f} s")

    s = load_scene(idx, *SUN)
    cam = PinholeCamera.from_fov(a.size, a.size, 50.0, (-0.02, 0.0, 0.0, 0.0, 0.0))
    r = Renderer(s, cam)
    site = np.array([s.site["x"], s.site["y"], float(s.height(s.site["x"], s.site["y"]))])
    poses = descent(site, a.frames)
    r.render(poses[0].R, poses[0].C, poses[0].t)  # compilation out of the timings
    rows, times = [], []
    for q in poses:
        c0, t0 = time.process_time(), time.perf_counter()
        f = r.render(q.R, q.C, q.t)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        times.append(wall)
        rows.append(
            (
                f"{q.altitude_m:8.0f}",
                f"{wall * 1e3:.0f}",
                f"{cpu * 1e3:.0f}",
                f"{r.steps.mean():.1f}",
                ", ".join(
                    f"{s.layers[i].name} {np.mean(f.layer == i) * 100:.0f}%"
                    for i in range(len(s.layers))
                ),
            )
        )
    print(f"\nframes {a.size}x{a.size}, 50 deg, with shadows (horizon maps), lunar-Lambert, noise:")
    percentile_table(rows, ("altitude m", "wall ms", "cpu ms", "steps/ray", "seen"))
    walls = np.array(times)
    print(
        f"mean {1 / walls.mean():.2f} fps wall-clock; cpu-bound estimate on 2 idle cores "
        f"{2 / (np.mean([float(x[2]) for x in rows]) / 1e3):.2f} fps"
    )
    mid = poses[len(poses) // 2]
    bench_open3d(s, cam, mid, float(np.median(walls)))

    fig6_strip(idx, site)

    bench_hil_scheduling(idx, a.hil, a.size, a.busy)
    if a.baseline is not None:
        bench_baseline(idx, a.baseline.resolve(), a.hil, a.size)
    return 0


if __name__ == "__main__":
    sys.exit(main())
