"""Data parallelism: the env batch split over all devices of one or several hosts, the same code on one.

A `Mesh` with one axis, "data", over the devices. Inside the compiled fine-tuning iteration
(`finetune.make_train_iteration(..., mesh=mesh)`):

- the episodes run under `map_envs`, a `jax.shard_map` of the per-env function over the data axis:
  each device steps only its own envs. (A plain `vmap` left to GSPMD would be gathered onto every
  device around MJX Warp's FFI call, which XLA cannot partition: measured, all 4 CPU devices then
  stepped all 4 envs.) Setups and per-env PRNG keys are drawn for the whole global batch first
  and then sliced, so a given env gets the same key whatever the device count;
- the per-env and per-step arrays after it (values, advantages, flattened steps, every PPO
  minibatch) are pinned to `data_sharding` with `constrain`, parameters and optimiser state are
  replicated, and XLA's SPMD partitioner turns the batch sums inside the losses into cross-device
  all-reduces: the gradient of a minibatch is the average over all its steps, on whichever device
  they live. Minibatches are drawn by one global permutation, exactly as on one device.

With `mesh=None` nothing is constrained and `map_envs` is a plain `vmap`: the single-device code.
The result on D devices equals the result on one for the same seed and global batch up to float
reduction order (tests/test_parallel.py: 4 CPU devices vs 1).

Several hosts: call `initialize_distributed` (flags, or the RFTF_COORDINATOR, RFTF_NUM_PROCESSES,
RFTF_PROCESS_ID environment variables) in every process before anything else touches JAX; then
`make_mesh()` spans the devices of all processes, and every process runs the same program. (MJX puts
its model on `jax.devices()[0]` unless told otherwise, a device of process 0 only: the env must place
it on `jax.local_devices()[0]`; see docs/parallel.md.)

    initialize_distributed()                # no-op unless a coordinator is given
    mesh = make_mesh()                      # or make_mesh(2): the first two devices
    state = replicate(state, mesh)
    step = finetune.make_train_iteration(env, cfg, mcfg, scene_ids, mesh=mesh)
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

DATA = "data"
BATCH = P(DATA)  # leading axis split over the data axis
ENV_COORDINATOR = "RFTF_COORDINATOR"
ENV_NUM_PROCESSES = "RFTF_NUM_PROCESSES"
ENV_PROCESS_ID = "RFTF_PROCESS_ID"


def make_mesh(devices: int | Sequence[jax.Device] | None = None) -> Mesh:
    """A one-axis mesh ("data") over `devices`: None for all devices of all processes
    (`jax.devices()`), an int n for the first n of them, or an explicit list."""
    available = jax.devices()
    if devices is None:
        devices = available
    elif isinstance(devices, int):
        if not 1 <= devices <= len(available):
            raise ValueError(f"asked for {devices} devices, but {len(available)} are available")
        devices = available[:devices]
    devices = list(devices)
    if not devices:
        raise ValueError("a mesh needs at least one device")
    return Mesh(np.asarray(devices, dtype=object), (DATA,))


def data_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over the data axis, the rest whole."""
    return NamedSharding(mesh, BATCH)


def replicated(mesh: Mesh) -> NamedSharding:
    """A full copy on every device of the mesh."""
    return NamedSharding(mesh, P())


def num_shards(mesh: Mesh | None) -> int:
    """Devices along the data axis (1 without a mesh)."""
    return 1 if mesh is None else mesh.shape[DATA]


def check_batch(global_batch: int, mesh: Mesh | None, what: str = "num_envs") -> int:
    """The per-device batch; ValueError unless `global_batch` splits evenly over the data axis."""
    n = num_shards(mesh)
    if global_batch < 1 or global_batch % n:
        raise ValueError(
            f"{what} = {global_batch} must be a positive multiple of the {n} devices of the mesh"
        )
    return global_batch // n


def replicate(tree: Any, mesh: Mesh | None) -> Any:
    """Puts every leaf of `tree` whole on every device of the mesh, or (mesh None) commits it to the
    first local device. On several hosts every process must pass the same values.

    Committing matters without a mesh too: jit keys its compilations on whether the arguments are
    committed, so a fresh state of uncommitted leaves (`jnp.zeros`, optax's `init`) and the committed
    state a step returns compiled the step twice (the tiny fine-tuning iteration: 27 s, then 32 s
    more, on the 2-core CPU)."""
    return jax.device_put(tree, jax.local_devices()[0] if mesh is None else replicated(mesh))


def shard_batch(tree: Any, mesh: Mesh | None) -> Any:
    """Splits the leading axis of every leaf of `tree` over the data axis (identity when mesh is None).
    Every process passes the whole global batch (the same values); it keeps only its devices' part."""
    if mesh is None:
        return tree
    for x in jax.tree.leaves(tree):
        check_batch(np.shape(x)[0], mesh, "leading axis")
    return jax.device_put(tree, data_sharding(mesh))


def constrain(tree: Any, mesh: Mesh | None, spec: P = BATCH) -> Any:
    """Inside jit: pins every leaf of `tree` to `spec` on the mesh (default: leading axis over "data").
    Identity when mesh is None."""
    if mesh is None:
        return tree
    return jax.lax.with_sharding_constraint(tree, NamedSharding(mesh, spec))


def map_envs(fn: Callable, mesh: Mesh | None) -> Callable:
    """`fn(shared, *per_env) -> out` for one env, mapped over a batch: returns
    `batched(shared, *batched_args) -> out` with a leading batch axis on every `batched_args` leaf and
    on the output.

    Without a mesh this is `jax.vmap(fn, in_axes=(None, 0, ...))`. With one, a `jax.shard_map` over
    the data axis (`shared` replicated, the batch split) of that vmap: each device runs its own slice
    of envs, which also keeps custom calls such as MJX Warp's local to a device. The batch must split
    evenly (`check_batch`). vma checking is off because MJX's loops start from unvarying constants.
    """

    def batched(shared, *args):
        in_axes = (None,) + (0,) * len(args)
        local = jax.vmap(fn, in_axes=in_axes)
        if mesh is None:
            return local(shared, *args)
        for x in jax.tree.leaves(args):
            check_batch(x.shape[0], mesh, "env batch")
        in_specs = (P(),) + (BATCH,) * len(args)
        mapped = jax.shard_map(local, mesh=mesh, in_specs=in_specs, out_specs=BATCH, check_vma=False)
        return mapped(shared, *args)

    return batched


@dataclasses.dataclass(frozen=True)
class DistributedConfig:
    """Where a multi-host run's coordinator is and which process this is."""

    coordinator: str
    num_processes: int
    process_id: int


def distributed_config(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    environ: Mapping[str, str] | None = None,
) -> DistributedConfig | None:
    """The multi-host settings from the arguments, each falling back to its environment variable
    (RFTF_COORDINATOR "host:port", RFTF_NUM_PROCESSES, RFTF_PROCESS_ID). None when no coordinator is
    given anywhere (a single-process run); ValueError when a coordinator is given without a valid
    process count and index."""
    env = os.environ if environ is None else environ
    coordinator = coordinator or env.get(ENV_COORDINATOR) or None
    if coordinator is None:
        if num_processes not in (None, 1) or process_id not in (None, 0):
            raise ValueError(f"num_processes / process_id need a coordinator address ({ENV_COORDINATOR})")
        return None

    def as_int(value, name, var):
        if value is None:
            value = env.get(var)
        if value is None or value == "":
            raise ValueError(f"a multi-host run needs {name} (flag or {var})")
        try:
            return int(value)
        except ValueError:
            raise ValueError(f"{name} must be an integer, got {value!r}") from None

    n = as_int(num_processes, "num_processes", ENV_NUM_PROCESSES)
    i = as_int(process_id, "process_id", ENV_PROCESS_ID)
    if n < 1:
        raise ValueError(f"num_processes must be >= 1, got {n}")
    if not 0 <= i < n:
        raise ValueError(f"process_id must be in [0, {n}), got {i}")
    if ":" not in coordinator:
        raise ValueError(f"coordinator must be host:port, got {coordinator!r}")
    return DistributedConfig(coordinator, n, i)


def initialize_distributed(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    environ: Mapping[str, str] | None = None,
) -> DistributedConfig | None:
    """Joins a multi-host run: `jax.distributed.initialize` with the settings of `distributed_config`,
    called only when a coordinator is given (by argument or RFTF_COORDINATOR). Returns the settings,
    or None (and does nothing) for a single-process run. Call it in every process, before any other
    JAX call."""
    cfg = distributed_config(coordinator, num_processes, process_id, environ)
    if cfg is not None:
        jax.distributed.initialize(
            coordinator_address=cfg.coordinator, num_processes=cfg.num_processes, process_id=cfg.process_id
        )
    return cfg


def is_main_process() -> bool:
    """True in process 0 (the one that should log and print); always True on one host."""
    return jax.process_index() == 0
