"""The integrator: camera, counter-based RNG, the path tracer (one bounce, fixed loop, lane
refill), batched whole-image rendering (:class:`.render.Renderer`), the exact fixed-point
accumulator and its checkpoints, devices and processes. Import from the modules themselves;
this file only makes the folder a regular package (so that a wheel ships it)."""
