"""Two DistributedDataParallel ranks on CPU (gloo): a stop reaches both, and both save at one step."""

from __future__ import annotations

import multiprocessing
import os
import signal
import socket
from pathlib import Path

import torch

STOP_AFTER_STEPS = 2


def _rank(rank: int, port: int, tmp: str, out: multiprocessing.Queue, nan_loss: bool = False) -> None:
    """One rank (a process each): rank 0 signals itself after STOP_AFTER_STEPS steps, or with
    ``nan_loss`` has a non-finite loss at that step instead."""
    import dataclasses
    import datetime

    import torch.distributed as dist

    import tracker.train.trainer as trainer_mod
    from tests.train.test_training import _config
    from tracker.train.config import train_config_from_dict
    from tracker.train.trainer import Trainer

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE="2")
    os.environ["LOCAL_RANK"] = str(rank)
    try:
        dist.init_process_group("gloo", timeout=datetime.timedelta(seconds=30))
        cfg = train_config_from_dict(_config(Path(tmp), samples_per_epoch=64, epochs=1))
        trainer = Trainer(cfg, out_dir=Path(tmp) / "out")
        # the weights each rank built, before DDP broadcasts rank 0's (a start-of-run validation
        # ran on them: with a seed per rank, on a mixture of models that never existed)
        built = float(sum(p.double().sum() for p in trainer.model.parameters()))
        step = trainer.train_step
        done = [0]

        loss = trainer_mod.tracking_loss

        def broken_loss(*args, **kwargs):
            terms = loss(*args, **kwargs)
            if rank == 0 and done[0] == STOP_AFTER_STEPS - 1:
                return dataclasses.replace(terms, total=terms.total * float("nan"))
            return terms

        if nan_loss:
            trainer_mod.tracking_loss = broken_loss

        def counted(batch):
            terms = step(batch)
            done[0] += 1
            if rank == 0 and done[0] == STOP_AFTER_STEPS and not nan_loss:
                os.kill(os.getpid(), signal.SIGTERM)  # `kill $(cat out/train.pid)`: rank 0 only
            return terms

        trainer.train_step = counted  # type: ignore[method-assign]
        out.put((rank, len(trainer.run()), "", built))
    except Exception as exc:  # reported to the test
        out.put((rank, -1, repr(exc), 0.0))
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _run_ranks(tmp_path: Path, nan_loss: bool = False) -> list[tuple[int, int, str, float]]:
    ctx = multiprocessing.get_context("spawn")
    out = ctx.Queue()
    port = _free_port()
    procs = [ctx.Process(target=_rank, args=(r, port, str(tmp_path), out, nan_loss)) for r in (0, 1)]
    for p in procs:
        p.start()
    try:
        return sorted(out.get(timeout=180) for _ in procs)
    finally:
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():  # a hung rank must not keep the CI's CPU
                p.kill()


def test_a_sigterm_to_rank_0_stops_and_checkpoints_every_rank_at_the_same_step(tmp_path):
    """Each rank decided alone: rank 0 saved and returned, rank 1 went on into the next step's
    all-reduce and died ("Connection closed by peer"; with NCCL it would hang), its RNG unsaved."""
    results = _run_ranks(tmp_path)
    assert [r[:3] for r in results] == [(0, STOP_AFTER_STEPS, ""), (1, STOP_AFTER_STEPS, "")]
    assert results[0][3] == results[1][3]  # one model built on both ranks
    state = torch.load(tmp_path / "out" / "last.pt", weights_only=False)
    for rank in (0, 1):
        rng = torch.load(tmp_path / "out" / "rng" / f"rank{rank}.pt", weights_only=False)
        assert rng["global_step"] == state["global_step"] == STOP_AFTER_STEPS


def test_a_non_finite_loss_on_one_rank_skips_the_step_on_every_rank(tmp_path):
    """Rank 0 raised on its NaN loss and left; rank 1 died in the next all-reduce (NCCL: a hang).
    The gradient is non-finite on both after the all-reduce, so both skip that step and go on."""
    results = _run_ranks(tmp_path, nan_loss=True)
    assert [r[:3] for r in results] == [(0, 8, ""), (1, 8, "")]  # 64 samples / (batch 4 x 2 ranks)
    state = torch.load(tmp_path / "out" / "last.pt", weights_only=False)
    assert all(torch.isfinite(v).all() for v in state["model"].values() if v.is_floating_point())
