"""Exact, order-free accumulation of sample batches, and the checkpoint that stores it.

Every batch of passes returns a float32 (npix, 3) sum of radiance. The accumulator turns each
into 64-bit fixed point (``round(x * 2**32)``, exact arithmetic from there on) and adds the
integers. Integer addition is associative, so the image does not depend on which device or
process rendered which batch, nor on the order the sums arrive in: one device, two devices, two
processes and a render resumed from a checkpoint give the same bits, as long as each batch's
float32 sum is the same (the same compiled pass function traces it).

The rounding costs at most 2**-33 (1.2e-10) of radiance per pixel and batch, far below a
float32 sum's own rounding for any pixel brighter than 0.002. A pixel's sum must stay below
2**30 (about 1e9: mean radiance times spp); beyond that :meth:`Accumulator.add` raises rather
than wrap.

A checkpoint (:meth:`Accumulator.save`, an ``.npz``) holds the integer sum, the number of samples
done, the seed, the batch size in passes and a fingerprint of everything else that decides the
image (scene, film, tracer settings, lane count). Paths draw their random numbers from a
counter-based generator keyed by (seed, pixel, sample index), so the next sample index is the
whole "seed position" and a resumed render continues exactly where the first one stopped.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import UsageError
from ..io.atomic import atomic_path

FIXED_POINT_BITS = 32
_SCALE = float(2**FIXED_POINT_BITS)
_LIMIT = 2**62  # |sum| in fixed point; leaves a factor 2 of headroom for one more batch
CHECKPOINT_VERSION = 1


def to_fixed(batch_sum: np.ndarray) -> np.ndarray:
    """float32 radiance sums -> int64 fixed point, ``round(x * 2**32)`` (exact: 2**32 is a
    power of two and a float32 times it is a float64 without rounding)."""
    return np.rint(np.asarray(batch_sum, np.float64) * _SCALE).astype(np.int64)


@dataclass
class Accumulator:
    """Sum of the finished batches of one render, in fixed point.

    ``total`` (npix, 3) int64, ``samples_done`` samples per pixel summed so far, ``passes``
    samples per pixel in every full batch, ``seed`` the render's seed, ``config`` the
    fingerprint of the settings that must match to resume (see module docstring).
    """

    total: np.ndarray
    samples_done: int
    passes: int
    seed: int
    config: str

    @classmethod
    def empty(cls, npix: int, passes: int, seed: int, config: str) -> Accumulator:
        return cls(np.zeros((npix, 3), np.int64), 0, int(passes), int(seed), config)

    def add(self, fixed_sum: np.ndarray, samples: int) -> None:
        """Add a batch (or a merged group of batches) already in fixed point."""
        new = self.total + fixed_sum
        if np.abs(new).max(initial=0) >= _LIMIT:
            raise UsageError("a pixel's radiance sum is beyond the exact accumulator's range (2^30); "
                             "render fewer samples or lower the emission")
        self.total = new
        self.samples_done += int(samples)

    def image(self, height: int, width: int) -> np.ndarray:
        """(H, W, 3) float32 mean of the samples done (zeros before the first batch)."""
        if self.samples_done == 0:
            return np.zeros((height, width, 3), np.float32)
        mean = self.total.astype(np.float64) / (_SCALE * self.samples_done)
        return mean.astype(np.float32).reshape(height, width, 3)

    def save(self, path: str | Path) -> None:
        """Write the checkpoint atomically (temporary file in the same folder, then rename)."""
        with atomic_path(path, ".tmp.npz") as tmp, open(tmp, "wb") as f:
            np.savez(f, version=CHECKPOINT_VERSION, total=self.total, samples_done=self.samples_done,
                     passes=self.passes, seed=self.seed, config=np.array(self.config))

    @classmethod
    def load(cls, path: str | Path) -> Accumulator:
        """Read a checkpoint; a missing, unreadable or foreign file is a one-line UsageError."""
        p = Path(path)
        if not p.is_file():
            raise UsageError(f"{p}: checkpoint not found")
        try:
            with np.load(p, allow_pickle=False) as z:
                version = int(z["version"])
                if version != CHECKPOINT_VERSION:
                    raise UsageError(f"{p}: version: checkpoint version {version}, expected {CHECKPOINT_VERSION}")
                total = np.asarray(z["total"])
                acc = cls(total, int(z["samples_done"]), int(z["passes"]), int(z["seed"]), str(z["config"]))
        except UsageError:
            raise
        except Exception as e:  # any corrupt or foreign file
            raise UsageError(f"{p}: not a glasspt checkpoint ({type(e).__name__}: {e})") from None
        if total.dtype != np.int64 or total.ndim != 2 or total.shape[1] != 3:
            raise UsageError(f"{p}: total: expected an (npix, 3) int64 sum, got {total.shape} {total.dtype}")
        return acc

    def check_matches(self, path: str | Path, npix: int, passes: int, seed: int, config: str, spp: int) -> None:
        """Raise a one-line UsageError naming the field unless this checkpoint can continue the
        render described by the arguments to exactly the image of an uninterrupted run."""
        where = str(path)
        if self.total.shape[0] != npix:
            raise UsageError(f"{where}: total: checkpoint has {self.total.shape[0]} pixels, the render {npix}")
        if self.seed != seed:
            raise UsageError(f"{where}: seed: checkpoint has seed {self.seed}, the render {seed}")
        if self.config != config:
            raise UsageError(f"{where}: config: the checkpoint was made with other scene or render settings")
        if self.passes != passes:
            raise UsageError(f"{where}: passes: checkpoint batches hold {self.passes} samples per pixel, "
                             f"this render's {passes} (use the same --spp and film size)")
        if self.samples_done > spp:
            raise UsageError(f"{where}: samples_done: checkpoint has {self.samples_done} spp, more than --spp {spp}")
        if self.samples_done % self.passes and self.samples_done != spp:
            raise UsageError(f"{where}: samples_done: checkpoint ends in a short last batch "
                             f"({self.samples_done} spp); it cannot be extended")
