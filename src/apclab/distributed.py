"""Training on several processes with torch.distributed: one rank per process, DistributedDataParallel.

Launch with `torchrun --nproc-per-node N -m apclab train ...`, or `apclab train --nproc N`, which runs
torchrun's launcher itself (`--standalone`: one node, a rendezvous on a free local port). Each rank:

- draws the same global minibatch of update k (`training.batch_indices(seed, k)`, as one process would) and
  takes its own contiguous shard of it (`shard`), so N ranks with global batch B train on exactly the
  episodes one process with batch B trains on;
- infers s2 for its own episodes (inference is per episode, eq. 1-2, so ranks need not talk);
- learns with s2 frozen (eq. 3-4) through DDP, which averages the gradients over ranks. Each rank's loss is
  its episodes' summed loss times N / B, so the average is the mean over the global batch whatever the shard
  sizes (B need not be a multiple of N; it must be at least N).

Rank 0 alone writes config.toml, run.json, metrics.jsonl and checkpoints. A checkpoint holds the global update
count only, nothing per rank, so a run resumes on any number of processes. Backend: gloo on CPU, nccl on CUDA
(one GPU per rank).
"""

from __future__ import annotations

import os
import signal
import sys
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from apclab.errors import ApclabError

TORCHRUN_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")
TIMEOUT = timedelta(minutes=10)  # a collective waiting this long for a rank fails instead of hanging


@dataclass(frozen=True)
class Ranks:
    """This process's place in the process group."""

    rank: int
    world_size: int
    local_world_size: int  # ranks on this node
    device: torch.device

    @property
    def main(self) -> bool:
        """Rank 0: the one that writes files."""
        return self.rank == 0


def under_torchrun() -> bool:
    """True in a process that torchrun started (it sets these variables for every rank)."""
    return all(k in os.environ for k in TORCHRUN_VARS)


def world_size() -> int:
    """Ranks in all, as torchrun announced them (1 outside torchrun)."""
    return int(os.environ["WORLD_SIZE"]) if under_torchrun() else 1


def local_world_size() -> int:
    """Ranks on this node, as torchrun announced them (1 outside torchrun)."""
    return int(os.environ.get("LOCAL_WORLD_SIZE", os.environ["WORLD_SIZE"])) if under_torchrun() else 1


def cpu_count() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def check_processes(nproc: int, batch_size: int) -> None:
    """Refuse a number of ranks that cannot train: fewer than 1, or more than the episodes of an update."""
    if nproc < 1:
        raise ApclabError(f"--nproc: must be >= 1, got {nproc}")
    if nproc > batch_size:
        raise ApclabError(f"{nproc} processes: more than the episodes per update (train.batch_size = "
                          f"{batch_size}); each rank needs at least one episode")


def check_device(device: str, local_ranks: int = 1) -> None:
    """Refuse `device` if it is unknown, or `cuda` without one GPU for each of the node's `local_ranks`."""
    if device not in ("cpu", "cuda"):
        raise ApclabError(f"--device: must be cpu or cuda, got {device!r}")
    if device == "cuda":
        if not torch.cuda.is_available():
            raise ApclabError("--device cuda: no CUDA device is visible (torch.cuda.is_available() is False)")
        if local_ranks > torch.cuda.device_count():
            raise ApclabError(f"--device cuda with {local_ranks} processes on this node: "
                              f"{torch.cuda.device_count()} CUDA device(s) visible; nccl needs one GPU per rank")


def init(device: str = "cpu") -> Ranks:
    """Join the process group that torchrun set up (env:// rendezvous): gloo on CPU, nccl on CUDA."""
    if not under_torchrun():
        missing = [k for k in TORCHRUN_VARS if k not in os.environ]
        raise ApclabError(f"distributed: not started by torchrun (missing {', '.join(missing)})")
    _die_with_launcher()
    local_rank = int(os.environ["LOCAL_RANK"])
    local_world = local_world_size()
    check_device(device, local_world)
    if device == "cuda":
        torch.cuda.set_device(local_rank)
        dev, backend = torch.device("cuda", local_rank), "nccl"
    else:
        dev, backend = torch.device("cpu"), "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend, timeout=TIMEOUT)
    return Ranks(dist.get_rank(), dist.get_world_size(), local_world, dev)


def current() -> Ranks | None:
    """The process group this process belongs to, whoever initialised it; None if there is none."""
    if not (dist.is_available() and dist.is_initialized()):
        return None
    if dist.get_backend() == "nccl":
        dev = torch.device("cuda", torch.cuda.current_device())
    else:
        dev = torch.device("cpu")
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", dist.get_world_size()))
    return Ranks(dist.get_rank(), dist.get_world_size(), local_world, dev)


def shutdown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def shard(idx: np.ndarray, ranks: Ranks | None) -> np.ndarray:
    """This rank's contiguous share of a global minibatch (sizes differ by at most one)."""
    if ranks is None or ranks.world_size == 1:
        return idx
    return np.array_split(idx, ranks.world_size)[ranks.rank]


def threads_per_rank(ranks: Ranks) -> int:
    """torch intra-op threads for one rank: the node's cores shared out (1 per rank on a 2-core machine
    with 2 ranks; more threads than cores made concurrent torch processes crawl here)."""
    return max(1, cpu_count() // ranks.local_world_size)


def _die_with_launcher() -> None:
    """torchrun starts each rank in a session of its own, so a launcher killed with SIGKILL (an OOM kill, a
    killed job) would leave its ranks training on, writing checkpoints into a run that is being resumed.
    On Linux, ask the kernel to kill this rank when its parent, the launcher, dies."""
    if not sys.platform.startswith("linux") or "TORCHELASTIC_RUN_ID" not in os.environ:
        return
    import ctypes

    pr_set_pdeathsig = 1
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(pr_set_pdeathsig, int(signal.SIGKILL), 0, 0, 0) != 0:
        return  # not fatal: the rank then outlives a killed launcher until its next collective fails
    if os.getppid() == 1:  # the launcher died before the request was made
        os._exit(1)


def launch(nproc: int, command: list[str]) -> int:
    """Run `python -m apclab COMMAND...` on `nproc` local ranks through torchrun's launcher (`--standalone`).

    Returns 0 when every rank succeeded; otherwise raises ApclabError naming the first rank that failed (that
    rank printed its own error first). Ctrl-C stops every rank.
    """
    from torch.distributed.elastic.multiprocessing.api import SignalException
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.run import parse_args, run

    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, cpu_count() // nproc)))
    if "GLOO_SOCKET_IFNAME" not in os.environ and Path("/sys/class/net/lo").exists():
        os.environ["GLOO_SOCKET_IFNAME"] = "lo"  # one node: ranks talk over loopback only
    args = parse_args(["--standalone", "--nnodes", "1", "--nproc-per-node", str(nproc), "--module", "apclab"])
    args.training_script_args = list(command)  # not through torchrun's parser, which would read `--nproc` as its own
    try:
        run(args)
    except ChildFailedError as e:
        rank, failure = e.get_first_failure()
        code = failure.exitcode
        how = f"exited with status {code}"
        if code < 0 and -code in signal.valid_signals():
            how = f"was killed by {signal.Signals(-code).name}"
        raise LaunchError(f"rank {rank} of {nproc} {how}; every rank was stopped", code) from None
    except SignalException as e:
        raise KeyboardInterrupt from e
    return 0


class LaunchError(ApclabError):
    """A rank of a launched run failed; `exitcode` is that rank's (2: it reported an apclab error)."""

    def __init__(self, message: str, exitcode: int):
        super().__init__(message)
        self.exitcode = exitcode
