"""A render run from the command line: previews, a deadline, checkpoints, resume, Ctrl-C.

:func:`run_render_job` drives :meth:`glasspt.integrator.render.Renderer.render_progressive` and
writes, always atomically (temporary file, then rename):

- the EXR and its PNG preview: every ``preview_every`` seconds (the mean of the samples done so
  far, its header saying how many), and at the end, also when the render stops at the time
  limit or on Ctrl-C with the finished batches;
- the checkpoint (``.npz``, see :mod:`glasspt.integrator.accumulator`) beside each preview and at
  the end when ``checkpoint`` is set, and at the end of any render cut short (default path
  ``OUT.ckpt.npz``). ``resume`` continues from it to exactly the image an uninterrupted render
  gives.

In a multi-process render every process renders, and process 0 alone writes files.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from .integrator.accumulator import Accumulator
from .integrator.render import ProgressiveResult, Renderer
from .io import write_exr, write_png


@dataclass
class RenderJob:
    """What to render and where: ``out`` is the EXR path (the PNG goes beside it)."""

    renderer: Renderer
    spp: int
    seed: int
    out: Path
    exposure: float = 0.0
    time_limit: float | None = None  # seconds from the start of the job
    preview_every: float | None = None  # seconds between previews
    checkpoint: Path | None = None
    resume: bool = False
    header: dict | None = None

def default_checkpoint_path(out: Path) -> Path:
    """``out/scene.exr`` -> ``out/scene.ckpt.npz``."""
    return out.with_suffix(".ckpt.npz")

def write_outputs(job: RenderJob, acc: Accumulator) -> None:
    """EXR + PNG of the accumulator's mean, and the checkpoint if the job keeps one (process 0
    only)."""
    if job.renderer.device_plan.process_index != 0:
        return
    r = job.renderer
    img = acc.image(r.height, r.width)
    meta = dict(job.header or {})
    meta.update({"glasspt_spp": str(acc.samples_done), "glasspt_spp_requested": str(job.spp),
                 "glasspt_seed": str(job.seed)})
    write_exr(job.out, img, extra_header=meta)
    write_png(job.out.with_suffix(".png"), img, exposure=job.exposure)
    if job.checkpoint is not None:
        acc.save(job.checkpoint)

def run_render_job(job: RenderJob, progress: Callable[[int, int], None] | None = None) -> ProgressiveResult:
    """Render, write previews at the interval, stop at the deadline; returns the result (its
    ``stopped`` says whether it stopped early). The final outputs are written here too."""
    r = job.renderer
    resume = None
    if job.resume:
        ckpt = job.checkpoint or default_checkpoint_path(job.out)
        resume = Accumulator.load(ckpt)
        resume.check_matches(ckpt, r.npix, r.passes_per_batch(job.spp), job.seed, r.config_fingerprint(),
                             job.spp)
    t_start = time.monotonic()
    last_preview = [t_start]

    def should_stop() -> bool:
        return job.time_limit is not None and time.monotonic() - t_start >= job.time_limit

    def want_snapshot() -> bool:
        return job.preview_every is not None and time.monotonic() - last_preview[0] >= job.preview_every

    def on_snapshot(acc: Accumulator) -> None:
        last_preview[0] = time.monotonic()
        write_outputs(job, acc)

    res = r.render_progressive(job.spp, job.seed, resume=resume, progress=progress, should_stop=should_stop,
                               want_snapshot=want_snapshot, on_snapshot=on_snapshot)
    if res.stopped is not None and job.checkpoint is None:
        job.checkpoint = default_checkpoint_path(job.out)  # a render cut short always keeps one
    if res.accumulator.samples_done > 0:
        write_outputs(job, res.accumulator)
    return res

