"""Which devices render, and how several processes share a render.

A render is a list of batches (each a run of whole passes over the film, see
:meth:`glasspt.integrator.render.Renderer.batches`). Batches are dealt out in rounds: round r
gives batch ``r * G + k`` to global slot k, where the G slots are every local device of every
process, process 0's first. Each device runs the same compiled pass function on its own inputs
(replicated to it with ``jax.device_put``), and JAX's asynchronous dispatch keeps all local devices
busy at once. Processes join through ``jax.distributed.initialize``; they exchange only a few
flags per round (finished? stop? snapshot?) and, when an image is wanted, their fixed-point sums
(:mod:`.accumulator`), with :func:`jax.experimental.multihost_utils.process_allgather`.

Why not one ``shard_map`` over a device mesh: XLA compiles a partitioned program differently
from the single-device one, and on this CPU a batch's float32 sums came out different in the
last bits (up to 2e-5 of a 4-pass sum) between meshes of one and two devices. Running the one
executable everywhere keeps every batch's bits the same wherever it runs, which is what makes
2 devices, 2 processes and a resumed render equal the single-device image exactly.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TypeAlias

import jax
import numpy as np

from ..errors import UsageError


def initialize_distributed(coordinator: str, num_processes: int, process_id: int) -> None:
    """Join a multi-process render: ``jax.distributed.initialize`` with the given coordinator
    (``HOST:PORT``, served by process 0). Must run before any JAX computation."""
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise UsageError(f"--process-id: must be in 0..{num_processes - 1} (got {process_id})")
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit():
        raise UsageError(f"--coordinator: expected HOST:PORT, got {coordinator!r}")
    try:
        jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes,
                                   process_id=process_id)
    except Exception as e:  # JAX raises runtime errors of several types here
        msg = " ".join(str(e).split())[:300] or type(e).__name__
        raise UsageError(f"--coordinator: cannot join the render at {coordinator}: {msg}") from None


# Which local devices render: None (the default device, or GLASSPT_DEVICES), "all", a count, or
# the devices themselves (see select_devices and Renderer.devices).
DeviceSpec: TypeAlias = str | int | list[jax.Device] | tuple[jax.Device, ...] | None


def select_devices(spec: str | int | None) -> list:
    """Local devices to render on: ``"all"`` every local device of the default platform, an
    integer N the first N of them; ``None`` the environment variable ``GLASSPT_DEVICES`` (same
    values) if it is set, else the default device alone (``glasspt fit --devices`` and
    ``glasspt.fit(devices=...)`` pass theirs here)."""
    local = jax.local_devices()
    if spec is None:
        spec = os.environ.get("GLASSPT_DEVICES") or None
    if spec is None:
        return local[:1]
    if spec == "all":
        return list(local)
    try:
        n = int(spec)
    except (TypeError, ValueError):
        raise UsageError(f"--devices: expected 'all' or a positive integer, got {spec!r}") from None
    if not 1 <= n <= len(local):
        raise UsageError(f"--devices: {n} requested, {len(local)} local device(s) available")
    return list(local[:n])


@dataclass(frozen=True)
class DevicePlan:
    """This process's devices and its place among all processes' slots."""

    devices: tuple
    process_index: int
    process_count: int
    first_slot: int  # global slot of devices[0]
    global_slots: int

    @classmethod
    def for_devices(cls, devices) -> DevicePlan:
        devices = tuple(devices)
        pcount = jax.process_count()
        if pcount == 1:
            return cls(devices, 0, 1, 0, len(devices))
        counts = _allgather(np.array([len(devices)], np.int32)).reshape(-1)
        pidx = jax.process_index()
        return cls(devices, pidx, pcount, int(counts[:pidx].sum()), int(counts.sum()))

    def my_slots(self, n_in_round: int) -> list[tuple[int, object]]:
        """(slot within the round, device) for the slots this process fills in a round of
        ``n_in_round`` batches."""
        out = []
        for k, dev in enumerate(self.devices):
            slot = self.first_slot + k
            if slot < n_in_round:
                out.append((slot, dev))
        return out

    def agree(self, ok: bool, stop: bool, snapshot: bool) -> tuple[bool, bool, bool]:
        """(all processes finished the round, any wants to stop, any wants a snapshot)."""
        if self.process_count == 1:
            return ok, stop, snapshot
        f = _allgather(np.array([ok, stop, snapshot], np.int32)).reshape(self.process_count, 3)
        return bool(f[:, 0].all()), bool(f[:, 1].any()), bool(f[:, 2].any())

    def sum_over_processes(self, total: np.ndarray) -> np.ndarray:
        """Sum of every process's int64 fixed-point partial sum (exact; x64 is not needed: the
        integers travel as pairs of uint32)."""
        if self.process_count == 1:
            return total
        words = np.ascontiguousarray(total, np.int64).view(np.uint32)
        parts = _allgather(words).reshape((self.process_count,) + words.shape)
        return np.ascontiguousarray(parts).view(np.int64).reshape((self.process_count,) + total.shape).sum(axis=0)


def _allgather(x: np.ndarray) -> np.ndarray:
    from jax.experimental import multihost_utils

    return np.asarray(multihost_utils.process_allgather(x, tiled=False))
