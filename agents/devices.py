"""The learner on several devices (data parallel) and several processes (`jax.distributed`).

`agents.learner` writes every step for one device's part of the envs, the
replay and the batch, with its reductions over the devices marked (psum,
pmax, the gradient mean); `DataParallel` runs those functions under
`jax.shard_map` over a 1-D mesh:

  - env states and running returns are split along their env axis;
  - the replay's leaves carry a leading device axis: each device owns the
    rows and the sum tree of its env columns; inside the map that axis is
    dropped, so each device runs the one-device replay code on its part;
  - parameters, target, optimiser state, key and counters are replicated.

With several processes the mesh spans all their devices; `to_host` and
`replicated_value` read the learner's arrays on each process.

On a CPU mesh every call waits for its result before returning. With
JAX's asynchronous dispatch, a host loop queues many sharded programs at
once, and XLA:CPU's in-process all-reduce then deadlocks (one device's
program waits in the rendezvous for the other device, which never gets a
thread): the learner's 250-block chunks at `cpu_value` size did so within
the first chunk in each of three tries. Waiting costs the overlap of dispatch with
compute, well under 1 ms of a ~40 ms block.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from mapping_jax.parallel import ENV_AXIS

SPLIT, WHOLE = PartitionSpec(ENV_AXIS), PartitionSpec()


class DataParallel:
    """jit + shard_map of the learner's functions over `mesh`; `state_type` is the TrainState class;
    `compiler_options` (jax.jit's) for init and the state functions."""

    def __init__(self, mesh: jax.sharding.Mesh, state_type: type, init: Callable,
                 compiler_options: dict[str, Any] | None = None) -> None:
        self.mesh, self.compiler_options = mesh, compiler_options
        self.wait = mesh.devices.flat[0].platform == "cpu"  # see the module docstring
        self.specs = state_type(variables=WHOLE, target_variables=WHOLE, opt_state=WHOLE, env_state=SPLIT,
                                replay=SPLIT, key=WHOLE, env_steps=WHOLE, updates=WHOLE, iteration=WHOLE,
                                episode_return=SPLIT, average_params=WHOLE)

        def init_stacked(key):  # `init` builds one device's replay: one copy per device
            ts = init(key)
            return ts.replace(replay=jax.tree.map(lambda x: jnp.broadcast_to(x, (mesh.size,) + x.shape), ts.replay))

        shape = jax.eval_shape(init_stacked, jax.random.PRNGKey(0))
        self.shardings = jax.tree.map(lambda spec, part: jax.tree.map(lambda _: NamedSharding(mesh, spec), part),
                                      self.specs, shape, is_leaf=lambda x: isinstance(x, PartitionSpec))
        self.init = jax.jit(init_stacked, out_shardings=self.shardings, compiler_options=compiler_options)

    def put(self, host_state) -> Any:
        """A host copy of a TrainState (a checkpoint) onto the mesh, split and replicated as the learner has it."""
        return jax.device_put(host_state, self.shardings)

    def _jit(self, fn: Callable, in_specs, out_specs, **jit_options) -> Callable:
        """jit(shard_map(fn)); on a CPU mesh each call blocks until its result is ready."""
        mapped = jax.jit(jax.shard_map(fn, mesh=self.mesh, in_specs=in_specs, out_specs=out_specs), **jit_options)
        if not self.wait:
            return mapped

        def call(*args):
            return jax.block_until_ready(mapped(*args))

        call.lower = mapped.lower  # for XLA's cost analysis (`experiments.bench_train`)
        call._cache_size = mapped._cache_size
        return call

    def state_fn(self, fn: Callable, metrics: bool = True) -> Callable:
        """Jitted (state donated) `fn(ts) -> (ts, metrics)` (or `-> ts`) run on each device's part of ts."""
        own = lambda ts: ts.replace(replay=jax.tree.map(lambda x: x[0], ts.replay))
        stacked = lambda ts: ts.replace(replay=jax.tree.map(lambda x: x[None], ts.replay))

        def run(ts):
            out = fn(own(ts))
            return (stacked(out[0]), out[1]) if metrics else stacked(out)

        out_specs = (self.specs, WHOLE) if metrics else self.specs
        # The state's shardings pinned to init's: XLA would otherwise return zero-size leaves (the proportional
        # scheme's empty rank signal) replicated, and the next call would compile the function again.
        whole = NamedSharding(self.mesh, WHOLE)
        out_shardings = (self.shardings, whole) if metrics else self.shardings
        return self._jit(run, (self.specs,), out_specs, donate_argnums=0, out_shardings=out_shardings,
                         compiler_options=self.compiler_options)

    def sample(self, sample: Callable) -> Callable:
        """(key, stacked replay, beta) -> each device's batch_size / D items, one device's after another
        (row, column and slot index that device's replay)."""
        def own(key, replay, beta):
            key = jax.random.fold_in(key, jax.lax.axis_index(ENV_AXIS))
            return sample(key, jax.tree.map(lambda x: x[0], replay), beta)

        return self._jit(own, (WHOLE, SPLIT, WHOLE), SPLIT)

    def gradient_step(self, step: Callable) -> Callable:
        """(variables, target, opt_state, updates, batch split as `sample` returns it, key) -> as `step`."""
        learner = (WHOLE,) * 4
        return self._jit(step, (*learner, SPLIT, WHOLE), (learner, (SPLIT, WHOLE)))


def replicated_value(x: jax.Array) -> np.ndarray:
    """The value of a replicated array (a counter), also where other processes hold copies of it."""
    return np.asarray(x.addressable_data(0))


def to_host(tree):
    """A NumPy copy of the learner's arrays, whole on every process (collective: with several processes
    (`jax.distributed`), every one of them must call it)."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)
