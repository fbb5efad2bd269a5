"""Two DistributedDataParallel ranks on CPU (gloo): a stop reaches both, and both save at one step."""

from __future__ import annotations

import multiprocessing
import os
import signal
import socket
from pathlib import Path

import torch

STOP_AFTER_STEPS = 2


def _rank(rank: int, port: int, tmp: str, out: multiprocessing.Queue) -> None:  # one process each
    import datetime

    import torch.distributed as dist

    from tests.train.test_training import _config
    from tracker.train.config import train_config_from_dict
    from tracker.train.trainer import Trainer

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE="2")
    os.environ["LOCAL_RANK"] = str(rank)
    try:
        dist.init_process_group("gloo", timeout=datetime.timedelta(seconds=30))
        cfg = train_config_from_dict(_config(Path(tmp), samples_per_epoch=64, epochs=1))
        trainer = Trainer(cfg, out_dir=Path(tmp) / "out")
        step = trainer.train_step
        done = [0]

        def counted(batch):
            terms = step(batch)
            done[0] += 1
            if rank == 0 and done[0] == STOP_AFTER_STEPS:
                os.kill(os.getpid(), signal.SIGTERM)  # `kill $(cat out/train.pid)`: rank 0 only
            return terms

        trainer.train_step = counted  # type: ignore[method-assign]
        out.put((rank, len(trainer.run()), ""))
    except Exception as exc:  # reported to the test
        out.put((rank, -1, repr(exc)))
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_a_sigterm_to_rank_0_stops_and_checkpoints_every_rank_at_the_same_step(tmp_path):
    """Each rank decided alone: rank 0 saved and returned, rank 1 went on into the next step's
    all-reduce and died ("Connection closed by peer"; with NCCL it would hang), its RNG unsaved."""
    ctx = multiprocessing.get_context("spawn")
    out = ctx.Queue()
    port = _free_port()
    procs = [ctx.Process(target=_rank, args=(r, port, str(tmp_path), out)) for r in (0, 1)]
    for p in procs:
        p.start()
    results = sorted(out.get(timeout=180) for _ in procs)
    for p in procs:
        p.join(timeout=60)
    assert results == [(0, STOP_AFTER_STEPS, ""), (1, STOP_AFTER_STEPS, "")]
    state = torch.load(tmp_path / "out" / "last.pt", weights_only=False)
    for rank in (0, 1):
        rng = torch.load(tmp_path / "out" / "rng" / f"rank{rank}.pt", weights_only=False)
        assert rng["global_step"] == state["global_step"] == STOP_AFTER_STEPS
