"""Spreading a batch of environments over devices (CPU cores, GPUs, hosts).

A single XLA CPU device runs one env step on one core. Started with
`XLA_FLAGS=--xla_force_host_platform_device_count=N` (see `cpu_devices_flag`),
the CPU shows up as N devices, and `shard_over_envs` splits the leading env
axis of every argument over them with `jax.shard_map`, so N cores (or N
accelerators) step disjoint slices of the batch at once.
"""

from __future__ import annotations

import os
from typing import Callable

import jax
from jax.sharding import PartitionSpec

ENV_AXIS = "envs"


def cpu_devices_flag(n: int | None = None) -> None:
    """Ask XLA for `n` CPU devices (default: one per core). Call before JAX initialises.

    Keeps any XLA_FLAGS the user set; does nothing if they already chose a device count.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        n = n or os.cpu_count() or 1
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


def ask_cpu_devices(n: int) -> None:
    """Have the CPU show up as `n` XLA devices (the `jax_num_cpu_devices` option).

    Takes effect only before JAX's first computation; once JAX runs, it does
    nothing (code that needs n devices checks `jax.device_count()`).
    """
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # the backend is already initialised
        pass


def start_processes(coordinator: str | None = None, num_processes: int | None = None,
                    process_id: int | None = None) -> None:
    """Join a run of several processes (`jax.distributed.initialize`), on one host or several.

    With no arguments the settings come from the environment, as on SLURM and
    similar clusters. On the CPU the processes talk through gloo collectives.
    Call before JAX's first computation. Raises ValueError on settings that
    do not fit together.
    """
    given = [coordinator is not None, num_processes is not None, process_id is not None]
    if any(given) and not all(given):
        raise ValueError("a coordinator address, the number of processes and this process's id go together: "
                         "give all three or none (none: read from the cluster's environment)")
    if num_processes is not None and not 0 <= process_id < num_processes:
        raise ValueError(f"process id must be in 0..{num_processes - 1}, got {process_id}")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator, num_processes, process_id)


def env_mesh(n_devices: int | None = None) -> jax.sharding.Mesh:
    """A 1-D mesh over the first `n_devices` local devices (default: all), axis name "envs".

    Automatic axes: inputs that are not yet sharded are split when they enter `shard_over_envs`.
    """
    n = n_devices or jax.local_device_count()
    return jax.make_mesh((n,), (ENV_AXIS,), axis_types=(jax.sharding.AxisType.Auto,))


def shard_over_envs(fn: Callable, mesh: jax.sharding.Mesh) -> Callable:
    """Run `fn` on each device's slice of the leading (env) axis of all inputs and outputs.

    `fn` must treat envs independently (vmapped code does); the batch size must
    be a multiple of the mesh size.
    """
    spec = PartitionSpec(ENV_AXIS)
    return jax.shard_map(fn, mesh=mesh, in_specs=spec, out_specs=spec)
