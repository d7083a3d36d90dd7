"""What a fit returns."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .loop import Iteration


@dataclass
class FitResult:
    """A fit's answer. Values are physical (ior, Kt channels, ...), by entry name; ``sigma`` and
    ``sigma_stderr`` give each Kt entry as the absorption coefficient -log Kt per scene unit
    (NaN for the other entries)."""

    names: list[str]
    initial: np.ndarray  # where the fit started (the scene's values or --init)
    start: np.ndarray  # where the loop started (after the global step)
    value: np.ndarray
    stderr: np.ndarray  # from the sandwich of the averaged steps (glasspt.inverse.errors)
    covariance: np.ndarray
    sigma: np.ndarray
    sigma_stderr: np.ndarray
    loss: float  # mean over the averaged steps of 0.5 * mean squared residual (each its own draw)
    check_loss: float  # the same at the estimate, every fitted pixel, a fresh seed, check_spp
    check_spp: int
    iterations: list[Iteration]
    scan: dict  # entry name -> list of the global step's levels (glasspt.inverse.basin.Level)
    paths: int  # paths traced by the whole fit (a forward-mode path counted once)
    wall_s: float
    stop_reason: str
    pixels_fitted: int = 0
    fitted_images: list[np.ndarray] = field(default_factory=list)  # per view: (H, W, 3) film at the estimate
    residual_images: list[np.ndarray] = field(default_factory=list)  # per view: fitted - target (H, W, C)
    view_names: list[str] = field(default_factory=list)
    gain_entries: int = 0  # the last entries of names are the views' gains (3 per view)
    averaged_steps: dict | None = None  # the averaged steps' renders the errors come from (glasspt.inverse.errors)
    extra: dict = field(default_factory=dict)

    @property
    def fitted_image(self) -> np.ndarray | None:
        """(H, W, 3) the first view's whole film at the estimate (gain applied), a fresh seed."""
        return self.fitted_images[0] if self.fitted_images else None

    @property
    def residual_image(self) -> np.ndarray | None:
        """(H, W, C) the first view's fitted film minus its target."""
        return self.residual_images[0] if self.residual_images else None

    @property
    def gains(self) -> np.ndarray | None:
        """(V, 3) each view's fitted gain per channel (None when the gains were not fitted)."""
        return self.value[self.value.size - self.gain_entries:].reshape(-1, 3) if self.gain_entries else None

    def material_values(self) -> dict[str, dict[str, float | list[float]]]:
        """The fitted values by material and field, ``{"glass": {"ior": 1.5, "Kt": [r, g, b]}}``
        (what :mod:`glasspt.scene.export` writes into a scene file)."""
        out: dict[str, dict[str, list[float]]] = {}
        material_entries = len(self.names) - self.gain_entries
        for name, v in zip(self.names[:material_entries], self.value[:material_entries], strict=True):
            material, field = name.rsplit(".", 1)
            out.setdefault(material, {}).setdefault(field.split("[")[0], []).append(float(v))
        return {m: {f: (v[0] if len(v) == 1 else v) for f, v in fs.items()} for m, fs in out.items()}

    def table(self) -> str:
        rows = [f"{'parameter':<22} {'initial':>9} {'fitted':>10} {'std err':>9}   sigma = -log Kt"]
        for i, n in enumerate(self.names):
            s = "" if not np.isfinite(self.sigma[i]) else f"   {self.sigma[i]:.4f} +- {self.sigma_stderr[i]:.2g}"
            rows.append(f"{n:<22} {self.initial[i]:>9.4f} {self.value[i]:>10.5f} {self.stderr[i]:>9.2g}{s}")
        return "\n".join(rows)
