"""Several processes (hosts, or GPUs started one process each) on JAX's distributed runtime.

`add_arguments` gives a command ``--distributed`` and, for a manual launch, ``--coordinator
HOST:PORT --num-processes N --process-id I``; without those three JAX detects the cluster
(SLURM, Open MPI, Kubernetes, ...). `initialize` joins the run before JAX starts its backend.
Every process logs as ``process i/n``; only `is_writer()` (process 0) writes reports, JSON
and figures. A process that dies stops the others: the coordination service notices its
missing heartbeats within ``--heartbeat-timeout`` seconds and ends every process with an
error; the waits this package starts itself (`barrier`) time out after ``--barrier-timeout``.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import socket

import jax

from jaxpose.errors import JaxposeInputError

log = logging.getLogger(__name__)
LOG_FORMAT = "%(levelname)s %(name)s: %(message)s"
_barriers = itertools.count()
_barrier_timeout_s = 3600


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("multi-process runs (jax.distributed)")
    g.add_argument("--distributed", action="store_true",
                   help="join a multi-process run: one process per host (or per GPU); the cluster is detected "
                        "unless --coordinator, --num-processes and --process-id are given")
    g.add_argument("--coordinator", metavar="HOST:PORT", help="process 0's address and a free port (manual launch)")
    g.add_argument("--num-processes", type=int, metavar="N", help="processes in the run (manual launch)")
    g.add_argument("--process-id", type=int, metavar="I", help="this process, 0..N-1 (manual launch)")
    g.add_argument("--init-timeout", type=int, default=300, metavar="S",
                   help="seconds to wait for every process to join")
    g.add_argument("--heartbeat-timeout", type=int, default=100, metavar="S",
                   help="seconds without a heartbeat after which a process counts as dead and the run ends")
    g.add_argument("--barrier-timeout", type=int, default=3600, metavar="S",
                   help="seconds a process waits for the others between stages (e.g. while process 0 "
                        "generates data or scores) before it gives up with an error")


def initialize(args: argparse.Namespace) -> None:
    """Join the run if ``--distributed``; then set up logging with this process's rank."""
    global _barrier_timeout_s
    manual = (args.coordinator, args.num_processes, args.process_id)
    if not args.distributed:
        if any(v is not None for v in manual):
            raise JaxposeInputError("--coordinator, --num-processes and --process-id need --distributed")
    else:
        if any(v is None for v in manual) and any(v is not None for v in manual):
            raise JaxposeInputError(
                "give all of --coordinator, --num-processes and --process-id (a manual launch) or none of them "
                "(JAX detects the cluster)"
            )
        _barrier_timeout_s = args.barrier_timeout
        try:
            jax.distributed.initialize(
                coordinator_address=args.coordinator,
                num_processes=args.num_processes,
                process_id=args.process_id,
                initialization_timeout=args.init_timeout,
                heartbeat_timeout_seconds=args.heartbeat_timeout,
            )
        except (RuntimeError, ValueError) as e:
            where = args.coordinator or "the detected cluster's coordinator"
            raise JaxposeInputError(f"--distributed: could not join the run at {where}: {e}") from e
    rank = f"process {jax.process_index()}/{jax.process_count()} " if jax.process_count() > 1 else ""
    logging.basicConfig(level=logging.INFO, format=rank + LOG_FORMAT, force=True)
    if jax.process_count() > 1:
        local = jax.local_devices()
        log.info(
            "on %s: %d local %s device(s) of %d in the run", socket.gethostname(), len(local), local[0].platform,
            jax.device_count(),
        )


def is_writer() -> bool:
    """Whether this process writes the run's reports, JSON and figures (process 0)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Wait until every process gets here; an error after ``--barrier-timeout`` seconds
    (a no-op in a single-process run)."""
    if jax.process_count() == 1:
        return
    # The client of jax.distributed.initialize: its barriers time out, unlike a collective.
    from jax._src.distributed import global_state

    key = f"jaxpose:{next(_barriers)}:{name}"
    log.info("waiting for the other processes at %s", name)
    try:
        global_state.client.wait_at_barrier(key, timeout_in_ms=_barrier_timeout_s * 1000)
    except Exception as e:  # the client raises XlaRuntimeError (DEADLINE_EXCEEDED, or a dead peer)
        raise RuntimeError(
            f"process {jax.process_index()}: the other processes did not reach '{name}' within "
            f"{_barrier_timeout_s} s (--barrier-timeout): {e}"
        ) from e
