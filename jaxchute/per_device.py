"""A sharded batch's chunk as one single-device program per device: how reproducible mode
(runtime.py) keeps a sweep on several devices bit for bit equal to the single run.

Why. XLA treats floating-point algebra as real algebra: its simplifier rewrites divisions
(``a / (b / c)`` as ``a * c / b``, ``a / c`` as ``a * (1 / c)``, ...), and which rewrites fire
depends on the graph it is given. A chunk sharded over a mesh of several devices is one
SPMD-partitioned module (``jax.shard_map``), whose device-local graph is not the graph of the
same batch compiled for one device: with two cases per device, two of the chunk's divisions stay
divisions in the partitioned module where the single-device one multiplies by a reciprocal
(XLA_FLAGS=--xla_dump_to of both, configs/small.toml: 20 divides against 18). One ulp of one
particle's velocity at one step, then chaos: a 2-device sweep of configs/small.toml differed
from the single run from t = 0.056 s on (docs/measurements.md, "Reproducible on any device
count"). Neither the batch's width (one device, any width: equal), nor the cases beside a case
(four copies of one case: the same difference), nor a reduction's order is the cause.

So in reproducible mode a batch sharded over devices runs as the single-device program on each
device's slots (jax dispatches each device's call without waiting, so the devices still run side
by side), its outputs assembled into arrays sharded as the partitioned program's would be.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec, SingleDeviceSharding

__all__ = ["PerDevice"]


class PerDevice:
    """fn(n_steps, *batched) over the slots of `mesh`'s devices, one jitted single-device program
    called per device on its block of slots. `out_specs`: the partition of each output (as
    shard_map's: PartitionSpec("cases") or PartitionSpec(None, "cases"))."""

    def __init__(self, fn, mesh, out_specs):
        self.jitted, self.mesh, self.out_specs = jax.jit(fn), mesh, tuple(out_specs)
        self.devices = list(mesh.devices.ravel())

    def _blocks(self, x):
        """x's block of slots on each device, in the mesh's order (a leaf without shards, such
        as float0 tangents, is cut on the host)."""
        n = len(self.devices)
        if isinstance(x, jax.Array) and len(x.addressable_shards) == n:
            by_device = {s.device: s.data for s in x.addressable_shards}
            return [by_device[d] for d in self.devices]
        per = np.shape(x)[0] // n
        return [x[k * per : (k + 1) * per] for k in range(n)]

    def _local(self, batched, k):
        """The arguments of device k's program: its block of every leaf of `batched` (arrays, or
        jax.ShapeDtypeStruct of the sharded batch for a program compiled ahead)."""
        leaves, tree = jax.tree_util.tree_flatten(batched)
        n, device = len(self.devices), self.devices[k]

        def local(x):
            if isinstance(x, jax.ShapeDtypeStruct):
                shape = (x.shape[0] // n, *x.shape[1:])
                return jax.ShapeDtypeStruct(shape, x.dtype, sharding=SingleDeviceSharding(device))
            return self._blocks(x)[k]

        return jax.tree_util.tree_unflatten(tree, [local(x) for x in leaves])

    def __call__(self, n_steps, *batched):
        return self._run([self.jitted] * len(self.devices), n_steps, batched)

    def _run(self, programs, n_steps, batched):
        """Each device's program on its block (dispatched one after another, run side by side),
        the outputs assembled."""
        outs = [
            program(jax.device_put(n_steps, self.devices[k]), *self._local(batched, k))
            for k, program in enumerate(programs)
        ]
        return tuple(
            jax.tree_util.tree_map(lambda *parts, spec=spec: self._assemble(parts, spec), *(o[i] for o in outs))
            for i, spec in enumerate(self.out_specs)
        )

    def _assemble(self, parts, spec: PartitionSpec):
        """One array of the devices' `parts`, sharded along the axis that `spec` names."""
        axis = list(spec).index("cases")
        shape = list(parts[0].shape)
        shape[axis] *= len(parts)
        return jax.make_array_from_single_device_arrays(tuple(shape), NamedSharding(self.mesh, spec), list(parts))

    def lower(self, n_steps, *batched):
        """As `jax.jit(...).lower` for chunk.Programs.compile_ahead: `.compile()` compiles every
        device's program for its block of `batched` (arrays or jax.ShapeDtypeStruct of the
        sharded batch) and returns a callable that takes the sharded arrays."""
        return _Lowered(self, n_steps, batched)

    def _cache_size(self):
        return self.jitted._cache_size()


class _Lowered:
    """A PerDevice chunk lowered for arguments shaped as `batched`; see PerDevice.lower."""

    def __init__(self, chunk: PerDevice, n_steps, batched):
        self.chunk, self.n_steps, self.batched = chunk, n_steps, batched

    def compile(self):
        chunk = self.chunk
        n_steps = jax.numpy.asarray(self.n_steps)
        programs = [
            chunk.jitted.lower(jax.device_put(n_steps, d), *chunk._local(self.batched, k)).compile()
            for k, d in enumerate(chunk.devices)
        ]
        return lambda n_steps, *batched: chunk._run(programs, n_steps, batched)
