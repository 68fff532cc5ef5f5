"""Pictures of the fusion: the diffusion steps (like the paper's fig. 5), DEM error maps and
histogram, and the report's stage timeline."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nodes.runtime.atomic import replaced_when_complete


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path) -> Path:
    path = Path(path)
    try:
        with replaced_when_complete(path, keep_suffix=True) as tmp:
            fig.savefig(tmp)
    finally:
        fig.clf()
    return path


def diffusion_figure(inc, path: str | Path) -> Path:
    """Panels: base u(0), conductivity a, site v, tapering mask, iterates u(i), u(n), and w on
    the blend grid; the site tile w at 0.3 m. ``inc`` is a ``blend.Inclusion`` made with
    ``snapshots``."""
    from nodes.fusion.dem import hillshade

    plt = _plt()
    panels = [
        ("a) base u(0)", inc.u0.data, "terrain"),
        ("b) conductivity a", inc.a.data, "magma"),
        ("c) site v - mean(v), block mean", inc.v_coarse.data, "RdBu_r"),
        ("d) tapering mask (block mean)", inc.mask_coarse.data, "gray"),
    ]
    from nodes.fusion.metrics import highpass

    def hp(z):
        return highpass(np.asarray(z, np.float64), 2.0)

    panels.append(("high-pass of u(0)", hp(inc.u0.data), "hp"))
    for i, s in sorted(inc.snapshots.items()):
        panels.append((f"high-pass of u({i})", hp(s.data), "hp"))
    panels.append(("high-pass of u(n)", hp(inc.u_n.data), "hp"))
    panels += [
        (f"h) u(n), n={inc.params['n']}", inc.u_n.data, "terrain"),
        ("i) w = u(n) + (v - mean v) mask", inc.blend.data, "terrain"),
    ]
    n = len(panels) + 1
    cols = 4
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 3.8 * rows), dpi=90)
    axes = np.atleast_1d(axes).ravel()
    lo, hi = np.nanpercentile(inc.u0.data, [1, 99])
    for ax, (title, data, cmap) in zip(axes, panels, strict=False):
        kw = {"vmin": lo, "vmax": hi} if cmap == "terrain" else {}
        if cmap == "hp":
            lim = float(np.percentile(np.abs(hp(inc.u0.data)), 99))
            cmap, kw = "RdBu_r", {"vmin": -lim, "vmax": lim}
        im = ax.imshow(data, cmap=cmap, **kw)
        ax.set_title(title, fontsize=9)
        ax.set_axis_off()
        fig.colorbar(im, ax=ax, fraction=0.046)
    ax = axes[len(panels)]
    ax.imshow(hillshade(inc.site.data, inc.site.res), cmap="gray")
    ax.set_title(f"site tile w, {inc.site.res:.2f} m (hillshade)", fontsize=9)
    ax.set_axis_off()
    for ax in axes[len(panels) + 1 :]:
        ax.set_axis_off()
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out


def error_maps(path: str | Path, errors: dict, limit: float = 2e-3) -> Path:
    """Side-by-side DEM - truth maps (metres, shown in mm), e.g. {"preview": e1, "final": e2}."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(errors), figsize=(6 * len(errors), 5), dpi=100)
    for ax, (name, e) in zip(np.atleast_1d(axes), errors.items(), strict=False):
        rms = float(np.sqrt(np.nanmean(e * e))) * 1e3
        im = ax.imshow(e * 1e3, cmap="RdBu_r", vmin=-limit * 1e3, vmax=limit * 1e3)
        ax.set_title(f"{name}: DEM - truth, RMSE {rms:.2f} mm", fontsize=10)
        ax.set_axis_off()
        fig.colorbar(im, ax=ax, label="mm", fraction=0.046)
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out


def resolution_figure(
    path: str | Path, curves: dict, features: list | None = None, res: float | None = None
) -> Path:
    """The transfer curves (``metrics.transfer_curve``, e.g. {"preview": c1, "final": c2})
    against wavelength, with the curve of a Gaussian blur of one ``res`` cell for scale;
    beside them each scored feature's recovered relief ratio against its size."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), dpi=100)
    ax = axes[0]
    for name, c in curves.items():
        ax.semilogx(c["wavelength_mm"], c["transfer"], marker=".", label=name)
    if res:
        lam = np.geomspace(2e3 * res, max(max(c["wavelength_mm"]) for c in curves.values()), 100)
        ax.semilogx(
            lam,
            np.exp(-2 * np.pi**2 * (res * 1e3) ** 2 / lam**2),
            "k:",
            label=f"truth blurred by a Gaussian of {res * 1e3:g} mm",
        )
    ax.axhline(0.5, color="gray", lw=0.8)
    ax.set_xlabel("wavelength (mm)")
    ax.set_ylabel("|cross spectrum| / truth power")
    ax.set_ylim(0, 1.15)
    ax.set_title("transfer: the share of the truth's relief kept in place", fontsize=10)
    ax.legend(fontsize=8)
    ax = axes[1]
    for kind, mk in (("stone", "^"), ("crater", "o")):
        fs = [f for f in (features or []) if f["kind"] == kind]
        if fs:
            ax.semilogx(
                [f["size"] * 1e3 for f in fs],
                [f["ratio"] for f in fs],
                mk,
                ms=3,
                alpha=0.6,
                label=f"{kind}s ({len(fs)})",
            )
    ax.axhline(1.0, color="gray", lw=0.8)
    ax.axhline(0.5, color="gray", lw=0.8, ls="--")
    ax.set_xlabel("size: stone length / crater diameter (mm)")
    ax.set_ylabel("DEM relief / truth relief")
    ax.set_title("per feature: stone height, crater depth", fontsize=10)
    if features:
        ax.legend(fontsize=8)
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out


def error_histogram(path: str | Path, errors: dict, limit_mm: float = 10.0) -> Path:
    """Histogram of DEM - truth (label -> (rows, cols) m, NaN ignored) in mm, clipped to
    +-``limit_mm``, one curve per DEM, written to ``path`` (PNG)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=100)
    bins = np.linspace(-limit_mm, limit_mm, 101)
    for label, e in errors.items():
        e = np.asarray(e, np.float64)
        e = e[np.isfinite(e)] * 1e3
        ax.hist(
            np.clip(e, -limit_mm, limit_mm), bins=bins, histtype="step", label=label, density=True
        )
    ax.set_xlabel("DEM - truth (mm; the outer bins hold all beyond)")
    ax.set_ylabel("density")
    ax.set_yscale("log")
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out


def timeline(path: str | Path, timings: dict) -> Path | None:
    """The stages' completion times (stage -> s from the start) as bars, written to
    ``path`` (PNG); None without any."""
    items = sorted((float(t), k) for k, t in timings.items() if isinstance(t, (int, float)))
    if not items:
        return None
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 0.35 * len(items) + 1.0), dpi=100)
    ax.barh([k for _, k in items], [t for t, _ in items], color="#4a7ab0")
    for i, (t, _) in enumerate(items):
        ax.text(t, i, f" {t:.0f} s", va="center", fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("s from the start of the run")
    fig.tight_layout()
    out = _save(fig, path)
    plt.close(fig)
    return out
