"""The output folder of a fit. Every file is written atomically (a temporary file renamed into
place), and the iteration history is rewritten after every iteration, so an interrupted fit
leaves complete files: the history so far, and whatever else it had finished.

- ``summary.json``: fitted values and standard errors (Kt also as sigma = -log Kt),
  covariance, losses, paths traced, wall time, stop reason, settings;
- ``history.json``: one record per loop step; ``scan.json``: the global step's levels (the
  profiled loss of each candidate ior, the spp it took and its margin);
- ``convergence.png``: loss and parameters against the step; ``scan.png``: the levels;
- ``fitted.exr`` / ``fitted.png``: the render at the solution (fresh seed);
- ``residual.exr`` / ``residual.png``: fitted minus target (PNG in false colour: red where the
  render is brighter, blue where darker).
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..errors import ImageError
from ..io import write_exr, write_figure_png, write_png
from ..io.atomic import atomic_path
from .loop import Iteration
from .result import FitResult


def write_json(path: Path, data) -> None:
    """Write JSON atomically."""
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        json.dump(data, f, indent=1)


def prepare_folder(out: Path) -> Path:
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ImageError(str(out), f"cannot create the output folder: {e.strerror}") from None
    return out


class HistoryWriter:
    """Rewrites ``history.json`` after each iteration."""

    def __init__(self, out: Path, names: list[str]):
        self.path = Path(out) / "history.json"
        self.names = names
        self.rows: list[dict] = []

    def __call__(self, it: Iteration) -> None:
        self.rows.append(asdict(it))
        write_json(self.path, {"names": self.names, "iterations": self.rows})


def residual_false_colour(res: np.ndarray) -> np.ndarray:
    """(H, W, 3) linear RGB of a residual image: red positive, blue negative, scaled to the
    99th percentile of |residual| (of the luminance-like mean over channels)."""
    m = np.mean(res, axis=-1)
    scale = float(np.percentile(np.abs(m), 99)) or 1.0
    v = np.clip(m / scale, -1.0, 1.0)
    out = np.zeros(m.shape + (3,), np.float32)
    out[..., 0] = np.maximum(v, 0.0)
    out[..., 2] = np.maximum(-v, 0.0)
    return out


def write_report(out: Path, result: FitResult, settings: dict) -> list[Path]:
    """Write the summary, plots and images of a finished fit; returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    written = []
    summary = {
        "parameters": {n: {"initial": float(result.initial[i]), "start": float(result.start[i]),
                           "value": float(result.value[i]), "stderr": float(result.stderr[i]),
                           "stderr_iterates": float(result.extra["stderr_iterates"][i]),
                           **({"sigma": float(result.sigma[i]), "sigma_stderr": float(result.sigma_stderr[i])}
                              if np.isfinite(result.sigma[i]) else {})}
                       for i, n in enumerate(result.names)},
        "covariance": result.covariance.tolist(),
        "loss": result.loss, "check_loss": result.check_loss, "check_spp": result.check_spp,
        "steps": len(result.iterations), "paths": result.paths, "spp": result.extra["spp"],
        "jacobian_spp": result.extra["jacobian_spp"], "pixels_per_step": result.extra["pixels_per_step"],
        "wall_s": result.wall_s, "stop_reason": result.stop_reason, "views": result.view_names,
        "gain_entries": result.gain_entries, "settings": settings,
    }
    write_json(out / "summary.json", summary)
    written.append(out / "summary.json")
    if result.scan:
        write_json(out / "scan.json", result.scan)
        written.append(out / "scan.json")
        fig, ax = plt.subplots(figsize=(4.5, 3.2))
        for name, levels in result.scan.items():
            for i, lv in enumerate(levels):
                loss = np.asarray(lv["loss"])
                span = max(float(loss.max() - loss.min()), 1e-30)
                ax.plot(lv["values"], (loss - loss.min()) / span + i, "o-", ms=3,
                        label=f"{name} level {i + 1} ({lv['block']} px blocks, {lv['spp']} spp)")
        ax.set_xlabel("ior")
        ax.set_ylabel("profiled loss, scaled per level (offset by level)")
        ax.legend(fontsize=6)
        fig.tight_layout()
        write_figure_png(out / "scan.png", fig)
        plt.close(fig)
        written.append(out / "scan.png")

    steps = [it.step for it in result.iterations]
    fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
    axes[0].semilogy(steps, [it.loss for it in result.iterations], "o-", ms=3)
    axes[0].set_xlabel("loop step")
    axes[0].set_ylabel("loss (each step's own draw)")
    thetas = np.array([it.theta for it in result.iterations]) if result.iterations else np.zeros((0, len(result.names)))
    for i, n in enumerate(result.names):
        axes[1].plot(steps, thetas[:, i] if len(thetas) else [], "o-", ms=3, label=n)
    axes[1].set_xlabel("loop step")
    axes[1].set_ylabel("value")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    write_figure_png(out / "convergence.png", fig)
    plt.close(fig)
    written.append(out / "convergence.png")

    several = len(result.fitted_images) > 1
    for v, (film, res) in enumerate(zip(result.fitted_images, result.residual_images, strict=True)):
        tag = f"_{result.view_names[v]}" if several else ""
        write_exr(out / f"fitted{tag}.exr", film)
        write_png(out / f"fitted{tag}.png", film)
        rgb = res if res.shape[-1] == 3 else np.repeat(res, 3, axis=-1)
        write_exr(out / f"residual{tag}.exr", rgb)
        write_png(out / f"residual{tag}.png", residual_false_colour(res))
        written += [out / f"fitted{tag}.exr", out / f"fitted{tag}.png", out / f"residual{tag}.exr",
                    out / f"residual{tag}.png"]
    return written
