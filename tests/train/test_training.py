"""The training loop on a tiny model and synthetic data: it learns, overfits, and resumes exactly."""

from __future__ import annotations

import itertools
import math
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from tests.train import fixtures
from tracker.runtime.crops import IMAGENET_MEAN, IMAGENET_STD
from tracker.train.config import TrainConfigError, load_train_config, train_config_from_dict
from tracker.train.data import EPOCH_STRIDE, VAL_EPOCH, collate
from tracker.train.processing import permute_channels
from tracker.train.trainer import CHECKPOINT, Trainer

TINY_MODEL = {
    "name": "tiny",
    "dim": 24,
    "heads": 2,
    "ffn_ratio": 2,
    "template_size": 32,
    "search_size": 64,
    "backbone": {"name": "shufflenet_v2", "pretrained": None, "frozen_bn": True},
    "tpn": {"blocks": 1},
    "fusion": {"kind": "concat", "num_templates": 3},
    "head": {"cls_out": 1, "hidden": 16},
}


def _config(tmp_path: Path, **over) -> dict:
    model = tmp_path / "tiny.yaml"
    model.write_text(yaml.safe_dump(TINY_MODEL))
    data_root = tmp_path / "data"
    if not data_root.exists():
        fixtures.write_local_images(data_root, names=("seqA", "seqB", "seqC"), n=30)
    cfg = {
        "name": "test",
        "model": str(model),
        "epochs": 2,
        "samples_per_epoch": 12,
        "data": {
            "sampler": "trident_pro",
            "max_gap": 10,
            "datasets": [{"kind": "local_img", "root": str(data_root), "exclude": ["seqC"]}],
            "forbidden_roots": [str(tmp_path / "clips")],
        },
        "val": {
            "datasets": [{"kind": "local_img", "root": str(data_root), "include": ["seqC"]}],
            "samples": 4,
            "every_epochs": 1,
            "batch_size": 4,
        },
        "phases": [
            {
                "start_epoch": 0,
                "template_size": 32,
                "search_size": 64,
                "batch_size": 4,
                "freeze_backbone": True,
            }
        ],
        "optim": {"lr": 1e-3},
        "runtime": {"device": "cpu", "amp": "none", "threads": 1, "num_workers": 0, "channels_last": False},
        "output": {"dir": str(tmp_path / "out"), "log_every_steps": 1},
    }
    cfg.update(over)
    return cfg


def _trainer(tmp_path: Path, out: str = "out", resume: bool = False, **over) -> Trainer:
    return Trainer(train_config_from_dict(_config(tmp_path, **over)), out_dir=tmp_path / out, resume=resume)


def _eval_loss(tr: Trainer, batch) -> float:
    from tracker.train.labels import build_labels
    from tracker.train.losses import tracking_loss

    tr.model.eval()
    with torch.no_grad():
        cls, ltrb = tr.model(batch["templates"], batch["search"])
        loss = tracking_loss(cls, ltrb, build_labels(batch["search_box"], cls.shape[-1]), tr.weights)
    return loss.total.item()


def _fixed_batch(tr: Trainer, n: int = 4):
    return collate([tr.samples[i] for i in range(n)])


def test_one_step_lowers_the_loss(tmp_path):
    torch.manual_seed(0)
    tr = _trainer(tmp_path)
    tr._apply_phase(tr.cfg.phase_at(0))
    batch = _fixed_batch(tr)
    before = _eval_loss(tr, batch)
    tr._train_mode()
    tr.train_step(batch)
    assert _eval_loss(tr, batch) < before


def test_fifty_steps_overfit_a_batch(tmp_path):
    torch.manual_seed(0)
    tr = _trainer(tmp_path, optim={"lr": 1e-2, "grad_clip": 1.0})
    tr._apply_phase(tr.cfg.phase_at(0))
    batch = _fixed_batch(tr)
    tr._train_mode()
    losses = [tr.train_step(batch).total.item() for _ in range(50)]
    assert losses[-1] < 0.5 * losses[0], losses[::10]


def test_a_non_finite_gradient_skips_the_step_and_a_run_of_them_stops_training(tmp_path):
    """Clipping spread one NaN gradient over every parameter and AdamW stepped on it: the loss of
    that step was finite, the weights (and the checkpoint saved next) all NaN."""
    from tracker.train.trainer import MAX_SKIPPED_STEPS

    torch.manual_seed(0)
    tr = _trainer(tmp_path)
    tr._apply_phase(tr.cfg.phase_at(0))
    batch = _fixed_batch(tr)
    tr._train_mode()
    param = next(p for p in tr.model.parameters() if p.requires_grad)
    hook = param.register_hook(lambda g: torch.full_like(g, float("nan")))
    before = {k: v.clone() for k, v in tr.model.named_parameters()}
    assert math.isfinite(tr.train_step(batch).total.item())
    assert all(torch.equal(before[k], v) for k, v in tr.model.named_parameters())  # nothing stepped
    with pytest.raises(FloatingPointError, match="non-finite gradients"):
        for _ in range(MAX_SKIPPED_STEPS):
            tr.train_step(batch)
    hook.remove()
    tr.skipped_steps = 0
    tr.train_step(batch)
    assert all(torch.isfinite(v).all() for v in tr.model.state_dict().values() if v.is_floating_point())
    assert any(not torch.equal(before[k], v) for k, v in tr.model.named_parameters())


def test_resumed_run_reproduces_the_loss_curve(tmp_path):
    full = _trainer(tmp_path, out="full").run()
    assert len(full) == 6  # 2 epochs × 12 samples / batch 4
    first = _trainer(tmp_path, out="split")
    part = first.run(max_steps=4)  # stops mid-epoch 1
    first.save_checkpoint()
    rest = _trainer(tmp_path, out="split", resume=True).run()
    assert part + rest == pytest.approx(full, rel=1e-5)
    rows = (tmp_path / "split" / "train.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 6  # the CSV continues without duplicate steps
    assert (tmp_path / "split" / "val.csv").read_text().count("\n") == 1 + 2


def test_a_run_resumed_in_fp16_from_one_without_a_loss_scale_starts_a_fresh_scale(tmp_path):
    """A disabled GradScaler saves {}; the fp16 run's enabled one refused to load it (a traceback)."""
    first = _trainer(tmp_path)
    first.run(max_steps=1)
    first.save_checkpoint()
    again = _trainer(tmp_path, out="again")
    # fp16 autocast needs CUDA: the scaler of a CUDA fp16 run, on the CPU
    again.scaler = torch.amp.GradScaler("cpu", enabled=True)
    assert again.load_checkpoint(tmp_path / "out" / "last.pt")
    assert again.scaler.is_enabled() and again.global_step == 1


def test_an_improved_epoch_writes_best_before_last(tmp_path, monkeypatch):
    """last.pt first: a kill between the writes left a best.pt of older weights that no later epoch
    replaced (last.pt already recorded the better IoU)."""
    tr = _trainer(tmp_path, epochs=1)
    written: list[str] = []
    real_save = tr.save_checkpoint
    monkeypatch.setattr(
        tr, "save_checkpoint", lambda *a: (written.append(a[0] if a else "last"), real_save(*a))
    )
    monkeypatch.setattr(tr, "validate", lambda: {"iou": 0.9, "loss": 1.0})
    monkeypatch.setattr(tr, "_record_val", lambda *_: None)
    tr.run()
    assert written[:2] == ["best.pt", "last"], written


def test_validation_at_start_records_the_starting_weights(tmp_path):
    val = {**_config(tmp_path)["val"], "at_start": True}
    torch.manual_seed(0)
    first = _trainer(tmp_path, out="a", val=val)
    start = first.validate()
    assert start is not None
    first.run(max_steps=1)
    rows = (tmp_path / "a" / "val.csv").read_text().strip().splitlines()
    assert len(rows) == 2 and rows[1].startswith("0,-1,0,")  # step 0, epoch −1, 0 samples
    assert float(rows[1].split(",")[4]) == pytest.approx(start["iou"], abs=1e-6)
    assert first.best_val_iou == pytest.approx(start["iou"], abs=1e-6)
    first.save_checkpoint()
    again = _trainer(tmp_path, out="a", val=val, resume=True)
    again.run()  # a resumed run does not validate its start again
    rows = (tmp_path / "a" / "val.csv").read_text().strip().splitlines()
    assert [r.split(",")[1] for r in rows[1:]] == ["-1", "0", "1"]


def _sigterm_after_second_step(tr: Trainer, monkeypatch, before=lambda: None) -> None:
    """Make ``tr`` raise SIGTERM in itself right after its second training step (``before`` first)."""
    real_step = tr.train_step
    calls = []

    def step_then_signal(batch):
        out = real_step(batch)
        calls.append(1)
        if len(calls) == 2:
            before()
            signal.raise_signal(signal.SIGTERM)
        return out

    monkeypatch.setattr(tr, "train_step", step_then_signal)


def test_sigterm_checkpoints_and_resume_continues(tmp_path, monkeypatch):
    tr = _trainer(tmp_path)
    _sigterm_after_second_step(tr, monkeypatch)
    losses = tr.run()
    assert len(losses) == 2 and (tmp_path / "out" / CHECKPOINT).is_file()
    again = _trainer(tmp_path, resume=True)
    assert again.global_step == 2 and again.step_in_epoch == 2
    assert len(again.run(max_steps=1)) == 1 and again.global_step == 3


def test_sigterm_to_the_process_group_still_checkpoints(tmp_path, monkeypatch):
    import multiprocessing
    import subprocess
    import time

    runtime = {**_config(tmp_path)["runtime"], "num_workers": 1}
    tr = _trainer(tmp_path, runtime=runtime)

    def signal_the_workers() -> None:
        workers = [p.pid for p in multiprocessing.active_children()]
        assert workers, "expected a data worker process"
        # From another process, as a group signal would come (torch's workers exit quietly
        # when their parent sends it).
        subprocess.run(["kill", "-TERM", *map(str, workers)], check=True)
        time.sleep(0.5)  # a worker that does not ignore the signal is gone by now

    _sigterm_after_second_step(tr, monkeypatch, before=signal_the_workers)
    losses = tr.run()
    assert len(losses) == 2 and (tmp_path / "out" / CHECKPOINT).is_file()


def test_curriculum_phase_changes_crop_size_and_freezing(tmp_path):
    tr = _trainer(
        tmp_path,
        phases=[
            {
                "start_epoch": 0,
                "template_size": 32,
                "search_size": 48,
                "batch_size": 4,
                "freeze_backbone": True,
            },
            {"start_epoch": 1, "template_size": 32, "search_size": 64, "batch_size": 6},
        ],
    )
    assert tr.samples[0].search.shape[-1] == 48
    assert tr.samples[EPOCH_STRIDE].search.shape[-1] == 64
    tr._apply_phase(tr.cfg.phase_at(0))
    assert not any(p.requires_grad for p in tr.model.backbone.parameters())
    tr._apply_phase(tr.cfg.phase_at(1))
    stem = tr.model.backbone.frozen_prefixes()
    for name, p in tr.model.backbone.named_parameters():
        assert p.requires_grad == (not name.startswith(stem))
    groups = {g["name"]: g["lr"] for g in tr.optimizer.param_groups}
    assert groups["backbone"] == pytest.approx(0.1 * groups["head"])
    assert len(tr.run()) == 3 + 2  # 12/4 steps, then ceil(12/6)


def test_shared_templates_batch(tmp_path):
    tr = _trainer(tmp_path, data={**_config(tmp_path)["data"], "searches_per_template": 2})
    item = tr.samples[0]
    assert item.templates.shape[0] == 3 and item.search.shape[0] == 2
    assert len(tr.run(max_steps=2)) == 2


def test_zero_max_steps_takes_no_step(tmp_path):
    """``--max-steps 0`` (the start-of-run validation alone, as BENCHMARKS.md uses it) had taken
    one training step: the limit was checked only after each step."""
    tr = _trainer(tmp_path)
    assert tr.run(max_steps=0) == [] and tr.global_step == 0 and tr.samples_seen == 0


def test_forbidden_root_is_refused(tmp_path):
    cfg = _config(tmp_path)
    cfg["data"]["forbidden_roots"] = [str(tmp_path / "data")]
    with pytest.raises(ValueError, match="forbidden"):
        Trainer(train_config_from_dict(cfg), out_dir=tmp_path / "o")


@pytest.mark.parametrize("listed", [None, [], ["{shared}/other"]], ids=["default", "none", "others"])
def test_shared_clips_are_always_forbidden(tmp_path, monkeypatch, listed):
    """A user's preset that names no forbidden folder, none (``[]``: that used to replace the clips
    default) or others still never trains on the evaluation clips."""
    monkeypatch.setenv("TSIAMTPN_SHARED", str(tmp_path / "shared"))
    clips = tmp_path / "shared" / "clips"
    fixtures.write_local_images(clips, names=("seqA", "seqB"), n=30)
    cfg = _config(tmp_path)
    if listed is None:
        del cfg["data"]["forbidden_roots"]
    else:
        cfg["data"]["forbidden_roots"] = listed
    cfg["data"]["datasets"] = [{"kind": "local_img", "root": str(clips)}]
    with pytest.raises(ValueError, match="forbidden"):
        Trainer(train_config_from_dict(cfg), out_dir=tmp_path / "o")


@pytest.mark.parametrize("linked", ["sequence", "image folder", "frame", "holder", "link to holder"])
def test_a_root_that_links_into_or_holds_the_clips_is_refused(tmp_path, monkeypatch, linked):
    """A sequence folder, its image folder or single frames linked into the clips, a root holding
    the clips folder, or a link to a folder holding it (before, only links one level down were
    looked at, and a link to the shared folder the clips lie in passed)."""
    monkeypatch.setenv("TSIAMTPN_SHARED", str(tmp_path / "shared"))
    clips = tmp_path / "shared" / "clips"
    fixtures.write_local_images(clips, names=("seqA", "seqB"), n=30)
    mix = tmp_path / "mix"
    fixtures.write_local_images(mix, names=("seqA", "seqB"), n=30)
    if linked == "sequence":
        shutil.rmtree(mix / "seqA")
        (mix / "seqA").symlink_to(clips / "seqA")
    elif linked == "image folder":
        shutil.rmtree(mix / "seqA" / "img")
        (mix / "seqA" / "img").symlink_to(clips / "seqA" / "img")
    elif linked == "frame":
        (mix / "seqA" / "img" / "000003.jpg").unlink()
        (mix / "seqA" / "img" / "000003.jpg").symlink_to(clips / "seqA" / "img" / "000003.jpg")
    elif linked == "link to holder":
        (mix / "all").symlink_to(tmp_path / "shared")
    else:
        mix = tmp_path / "shared"
    cfg = _config(tmp_path)
    cfg["data"]["datasets"] = [{"kind": "local_img", "root": str(mix)}]
    with pytest.raises(
        ValueError, match="holds, the forbidden" if linked == "holder" else "leads into the forbidden"
    ):
        Trainer(train_config_from_dict(cfg), out_dir=tmp_path / "o")


def _index(folder: Path, entries: list[dict]) -> None:
    import json

    (folder / "index.json").write_text(json.dumps(entries))


def test_frames_shared_with_the_clips_by_source_are_left_out(tmp_path, monkeypatch):
    """UAV123's ranges of one video share their boundary frame: car16_2 starts on the last frame of
    the dev clip car16_1, and every preset trained on it. Such frames are now cut off, and a
    sequence sharing frames inside its range is left out."""
    from tracker.train.config import DatasetConfig
    from tracker.train.data import open_dataset
    from tracker.train.readers import read_local_images

    monkeypatch.setenv("TSIAMTPN_SHARED", str(tmp_path / "shared"))
    clips = tmp_path / "shared" / "clips"
    clips.mkdir(parents=True)
    source = {"source_repo": "lab/uav", "source_path": "seq/car16"}
    _index(
        clips,
        [
            {"name": "car16_1", **source, "source_frames": "000001.jpg .. 000139.jpg"},
            {
                "name": "car17",
                "source_repo": "lab/uav",
                "source_path": "seq/car17",
                "source_frames": "000500.jpg .. 000510.jpg",
            },
        ],
    )
    train = tmp_path / "train"
    fixtures.write_local_images(train, names=("car16_2", "inside", "other"), n=30)
    _index(
        train,
        [
            {"name": "car16_2", **source, "source_frames": "000139.jpg .. 000168.jpg"},
            # the same frames published again elsewhere: a copy listed by the index
            {
                "name": "inside",
                "source_repo": "mirror/uav",
                "source_path": "car17",
                "source_frames": "000495.jpg .. 000524.jpg",
                "identical_frames_also_in": ["lab/uav:seq/car17 (named car17 there)"],
            },
            {"name": "other", **source, "source_frames": "000140.jpg .. 000169.jpg"},
        ],
    )
    ds = open_dataset(DatasetConfig(kind="local_img", root=str(train)), [])
    by_name = {seq.name: seq for seq in ds.sequences}
    full = {seq.name: seq for seq in read_local_images(train).sequences}
    assert len(by_name["car16_2"]) == 29 and by_name["car16_2"].frames[0] == full["car16_2"].frames[1]
    assert np.array_equal(by_name["car16_2"].boxes_px, full["car16_2"].boxes_px[1:])
    assert "inside" not in by_name  # a copy of the clip car17's frames, inside its range
    from tracker.train.readers import _source_range

    assert _source_range({"source_frames": "img000012.jpg .. img000340.jpg"}) == (12, 340)  # UAVDT's
    assert len(by_name["other"]) == 30  # no frame in common


@pytest.mark.parametrize("damage", ["empty", "truncated", "garbage"])
def test_a_damaged_checkpoint_is_refused_naming_it(tmp_path, damage):
    """An empty or cut-short last.pt (power cut mid-write, before the fsync) was a bare EOFError or
    zip error on --resume, naming no file."""
    cfg = train_config_from_dict(_config(tmp_path))
    path = Trainer(cfg, out_dir=tmp_path / "o").save_checkpoint()
    assert path is not None and path.stat().st_size > 1000
    damaged = {"empty": b"", "garbage": b"not a checkpoint at all", "truncated": path.read_bytes()[:-5000]}
    path.write_bytes(damaged[damage])
    with pytest.raises(RuntimeError, match=f"checkpoint {path} cannot be read"):
        Trainer(cfg, out_dir=tmp_path / "o").load_checkpoint(path)


def test_config_errors_name_the_field(tmp_path):
    cfg = _config(tmp_path)
    cfg["optim"] = {"lr": "fast"}
    with pytest.raises(TrainConfigError, match="optim.lr"):
        train_config_from_dict(cfg)
    cfg = _config(tmp_path)
    cfg["phases"] = [{"start_epoch": 1}]
    with pytest.raises(TrainConfigError, match="phases"):
        train_config_from_dict(cfg)


@pytest.mark.parametrize(
    ("section", "option", "value"),
    [
        ("optim", "backbone_lr_scale", -1.0),  # trained as gradient ascent, no error
        ("optim", "gate_lr_scale", -5.0),
        ("optim", "lr_drop_gamma", 0.0),
        ("optim", "weight_decay", -1.0),  # AdamW's own error, deep in Trainer()
        ("runtime", "seed", -1),  # crashed at the first sample
        ("augment", "search_factor", 0.0),
        ("augment", "scale_jitter", -1.0),
    ],
)
def test_values_that_broke_training_quietly_are_refused(tmp_path, section, option, value):
    cfg = _config(tmp_path)
    cfg[section] = {**cfg.get(section, {}), option: value}
    with pytest.raises(TrainConfigError, match=rf"train config: {section}\."):
        train_config_from_dict(cfg)


@pytest.mark.parametrize(
    ("entry", "unread"),
    [
        ({"kind": "coco", "root": "c", "include": ["x"]}, "include"),
        ({"kind": "local_det", "root": "d", "exclude": ["x"]}, "exclude"),
        ({"kind": "lasot", "root": "l", "split_file": "s.txt"}, "split_file"),
        ({"kind": "got10k", "root": "g", "chunks": [0]}, "chunks"),
    ],
)
def test_a_dataset_field_its_kind_does_not_read_is_refused(tmp_path, entry, unread):
    """Ignored without a word: a validation entry narrowed with one validated on everything."""
    cfg = _config(tmp_path)
    cfg["data"]["datasets"].append(entry)
    with pytest.raises(TrainConfigError, match=rf"\({entry['kind']}\): {unread} not read"):
        train_config_from_dict(cfg)


def test_zero_searches_per_template_is_a_config_error_not_a_division_by_zero(tmp_path):
    cfg = _config(tmp_path)
    cfg["data"]["searches_per_template"] = 0
    with pytest.raises(TrainConfigError, match="searches_per_template"):
        train_config_from_dict(cfg)


def test_every_ratio_zero_is_refused_and_validation_every_zero_epochs_means_never(tmp_path):
    cfg = _config(tmp_path)
    cfg["data"]["datasets"][0]["ratio"] = 0.0
    with pytest.raises(TrainConfigError, match="ratio"):
        train_config_from_dict(cfg)
    never = {**_config(tmp_path)["val"], "every_epochs": 0}  # the documented "never" was refused
    tr = _trainer(tmp_path, val=never)
    tr.run()
    assert (
        not (tmp_path / "out" / "val.csv").exists()
        or (tmp_path / "out" / "val.csv").read_text().count("\n") <= 1
    )


@pytest.mark.parametrize(
    "preset",
    [
        "local",
        "local-ft",
        "local-neg",
        "local-neg-sf4",
        "local-neg-paste",
        "gpu-burst",
        "local-shufflenet",
        "local-shufflenet-neg",
        "paper",
        "got10k-only",
    ],
)
def test_presets_load(preset):
    cfg = load_train_config(Path(__file__).resolve().parents[2] / "configs" / "train" / f"{preset}.yaml")
    assert cfg.data.datasets and cfg.epochs >= 1


def test_overrides_change_a_preset_and_bad_ones_are_named():
    preset = Path(__file__).resolve().parents[2] / "configs" / "train" / "local-neg.yaml"
    base = load_train_config(preset)
    cfg = load_train_config(
        preset, ["data.distractor_prob=0.5", "output.dir=runs/x", "epochs=3", "phases=[{start_epoch: 0}]"]
    )
    assert (cfg.data.distractor_prob, cfg.output.dir, cfg.epochs) == (0.5, "runs/x", 3)
    assert [p.search_size for p in cfg.phases] == [320]
    assert base.data.distractor_prob == 0.3 and cfg.optim == base.optim
    with pytest.raises(TrainConfigError, match="data.distractor_prob"):
        load_train_config(preset, ["data.distractor_prob=lots"])
    with pytest.raises(TrainConfigError, match="distractor_prob"):
        load_train_config(preset, ["distractor_prob=0.5"])
    with pytest.raises(TrainConfigError, match=r"expected \[section.\]option=value"):
        load_train_config(preset, ["data..ratio=1"])
    with pytest.raises(TrainConfigError, match="is not a section"):
        load_train_config(preset, ["epochs.count=3"])
    with pytest.raises(TrainConfigError, match="not valid YAML"):
        load_train_config(preset, ["optim.lr=[1"])


def test_resume_takes_the_schedule_from_the_config(tmp_path):
    tr = _trainer(tmp_path)
    tr.save_checkpoint()
    again = _trainer(tmp_path, resume=True, optim={"lr": 1e-3, "lr_drop_epoch": 1, "lr_drop_gamma": 0.5})
    assert again.scheduler.step_size == 1 and again.scheduler.gamma == 0.5


def test_distillation_lowers_its_loss_and_loads_as_a_backbone(tmp_path):
    from tracker.model.backbones import build_backbone
    from tracker.train.distill import distil

    cfg = train_config_from_dict(_config(tmp_path))
    out = tmp_path / "student.pth"
    torch.manual_seed(0)
    losses = distil(cfg, out, steps=12, batch_size=4, crop_size=64, lr=3e-3)
    assert sum(losses[-3:]) < sum(losses[:3])
    backbone = build_backbone("shufflenet_v2", True, str(out))
    assert torch.equal(backbone.state_dict()["conv1.0.weight"], torch.load(out)["conv1.0.weight"])


def test_cli_rejects_a_bad_config(tmp_path):
    import argparse

    from tracker.train.cli import add_train_arguments, run_train

    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({**_config(tmp_path), "epochz": 3}))
    parser = argparse.ArgumentParser()
    add_train_arguments(parser)
    assert run_train(parser.parse_args(["--config", str(bad)])) == 2
    good = tmp_path / "good.yaml"
    good.write_text(yaml.safe_dump(_config(tmp_path)))
    assert run_train(parser.parse_args(["--config", str(good), "--set", "optim.lr=fast"])) == 2
    broken = tmp_path / "broken.yaml"
    broken.write_text("epochs: [3\n")
    assert run_train(parser.parse_args(["--config", str(broken)])) == 2


def test_cli_refuses_a_fresh_start_over_a_run_without_resume(tmp_path):
    """Forgetting --resume cut the old run's train.csv/val.csv and overwrote its last.pt."""
    import argparse

    from tracker.train.cli import add_train_arguments, run_train

    good = tmp_path / "good.yaml"
    good.write_text(yaml.safe_dump(_config(tmp_path)))
    out = tmp_path / "run"
    Trainer(train_config_from_dict(_config(tmp_path)), out_dir=out).save_checkpoint()
    (out / "train.csv").write_text("step,loss\n1,2.0\n")
    parser = argparse.ArgumentParser()
    add_train_arguments(parser)
    assert run_train(parser.parse_args(["--config", str(good), "--out", str(out), "--max-steps", "1"])) == 2
    assert (out / "train.csv").read_text() == "step,loss\n1,2.0\n"


def test_export_writes_weights_and_card_that_load(tmp_path):
    from tracker.model.weights import card_sha256, load_model
    from tracker.train.export import export

    tr = _trainer(tmp_path)
    tr.run(max_steps=1)
    ckpt = tr.save_checkpoint()
    path, sha = export(ckpt, "tiny-test", out_dir=tmp_path / "weights")
    card = path.with_suffix(".md").read_text()
    assert card_sha256(path.with_suffix(".md")) == sha and "Samples seen: 4" in card
    model, cfg = load_model(path, sha)
    assert cfg.dim == 24 and cfg.backbone.pretrained is None
    batch = _fixed_batch(tr, 2)
    tr.model.eval()
    with torch.no_grad():
        want = tr.model(batch["templates"], batch["search"])[1]
        got = model(batch["templates"], batch["search"])[1]
    assert torch.allclose(want, got, atol=2e-2, rtol=2e-2)  # fp16 weights


EXPORTED = ["tiny-test.md", "tiny-test.safetensors"]


def test_export_refuses_weights_fp16_cannot_hold_and_keeps_the_earlier_export(tmp_path):
    """A weight beyond fp16's range became inf: the file exported, loaded and passed its SHA check."""
    from tracker.model.weights import WeightsError, load_model
    from tracker.train.export import export

    tr = _trainer(tmp_path)
    tr.run(max_steps=1)
    good = tr.save_checkpoint()
    path, sha = export(good, "tiny-test", out_dir=tmp_path / "weights")
    with torch.no_grad():
        next(tr.model.parameters()).view(-1)[0] = 1e5
    with pytest.raises(WeightsError, match="range"):
        export(tr.save_checkpoint(), "tiny-test", out_dir=tmp_path / "weights")
    load_model(path, sha)  # the earlier export stands, card and all
    assert sorted(p.name for p in (tmp_path / "weights").iterdir()) == [
        "tiny-test.md",
        "tiny-test.safetensors",
    ]


def test_a_card_that_fails_to_render_leaves_the_earlier_export_loadable(tmp_path, monkeypatch):
    """The weights were written first: a card that then failed left new weights beside the old
    card, whose SHA-256 refused them (a shipped default would no longer load)."""
    import tracker.train.export as export_mod
    from tracker.model.weights import load_model

    tr = _trainer(tmp_path)
    tr.run(max_steps=1)
    ckpt = tr.save_checkpoint()
    path, _ = export_mod.export(ckpt, "tiny-test", out_dir=tmp_path / "weights")
    tr.run(max_steps=1)
    ckpt = tr.save_checkpoint()

    def broken(*args, **kwargs):
        raise KeyError("samples_per_s")

    monkeypatch.setattr(export_mod, "model_card", broken)
    with pytest.raises(KeyError):
        export_mod.export(ckpt, "tiny-test", out_dir=tmp_path / "weights")
    load_model(path)  # checked against its card
    assert sorted(p.name for p in (tmp_path / "weights").iterdir()) == [
        "tiny-test.md",
        "tiny-test.safetensors",
    ]


def test_export_records_the_crop_sizes_of_the_last_trained_phase(tmp_path):
    from tracker.model.weights import load_model
    from tracker.train.export import export

    phases = [
        {"start_epoch": 0, "template_size": 32, "search_size": 64, "batch_size": 4, "freeze_backbone": True},
        {"start_epoch": 1, "template_size": 48, "search_size": 96, "batch_size": 4, "freeze_backbone": True},
    ]
    no_val = {**_config(tmp_path)["val"], "every_epochs": 9}
    tr = _trainer(tmp_path, phases=phases, samples_per_epoch=4, val=no_val)
    tr.run(max_steps=1)
    first = export(tr.save_checkpoint(), "after-first", out_dir=tmp_path / "w")[0]
    assert (load_model(first)[1].template_size, load_model(first)[1].search_size) == (32, 64)
    tr.run()
    second = export(tr.save_checkpoint(), "after-second", out_dir=tmp_path / "w")[0]
    assert (load_model(second)[1].template_size, load_model(second)[1].search_size) == (48, 96)
    assert "crops 48/96" in second.with_suffix(".md").read_text()  # the card said the model file's 32/64


CURRICULUM = [
    {"start_epoch": 0, "template_size": 32, "search_size": 64, "batch_size": 4, "freeze_backbone": True},
    {"start_epoch": 1, "template_size": 48, "search_size": 96, "batch_size": 4, "freeze_backbone": True},
]


def test_export_of_a_mid_epoch_checkpoint_takes_the_phase_of_its_last_step(tmp_path):
    from tracker.model.weights import load_model
    from tracker.train.export import export

    no_val = {**_config(tmp_path)["val"], "every_epochs": 9}
    tr = _trainer(tmp_path, phases=CURRICULUM, samples_per_epoch=8, val=no_val)  # 2 steps an epoch
    tr.run(max_steps=3)  # epoch 0, then the first step of epoch 1 (the second phase)
    assert (tr.epoch, tr.step_in_epoch) == (1, 1)
    cfg = load_model(export(tr.save_checkpoint(), "mid-epoch", out_dir=tmp_path / "w")[0])[1]
    assert (cfg.template_size, cfg.search_size) == (48, 96)


def test_validation_runs_at_the_crop_sizes_the_run_ends_at(tmp_path):
    tr = _trainer(tmp_path, phases=CURRICULUM)  # the model file says 32/64
    assert tr.val_samples is not None
    item = tr.val_samples[VAL_EPOCH * EPOCH_STRIDE]
    assert (item.templates.shape[-1], item.search.shape[-1]) == (48, 96)
    val = tr.validate()  # labels on the 6 × 6 grid of these crops, not the model file's 4 × 4
    assert val is not None and all(np.isfinite(v) for v in val.values())


def test_export_records_the_crop_factors_the_samples_were_cut_with(tmp_path):
    from tracker.model.weights import load_model
    from tracker.train.export import export

    tr = _trainer(tmp_path, augment={"search_factor": 4.0, "template_factor": 1.25})
    tr.run(max_steps=1)
    cfg = load_model(export(tr.save_checkpoint(), "sf4", out_dir=tmp_path / "w")[0])[1]
    assert (cfg.search_factor, cfg.template_factor) == (4.0, 1.25)
    with pytest.raises(TrainConfigError, match="model_overrides"):
        train_config_from_dict(_config(tmp_path, model_overrides={"search_factor": 4.0}))


def test_negative_samples_share_and_labels(tmp_path):
    tr = _trainer(tmp_path, data={**_config(tmp_path)["data"], "distractor_prob": 0.5})
    boxes = [tr.samples[i].search_box[0] for i in range(60)]
    absent = sum(not b.any() for b in boxes)
    assert 15 <= absent <= 45  # ~30 of 60
    assert tr.val_samples is not None and all(tr.val_samples[i].search_box[0].any() for i in range(10))
    batch = _fixed_batch(tr, 8)
    tr._apply_phase(tr.cfg.phase_at(0))
    tr._train_mode()
    assert torch.isfinite(tr.train_step(batch).total)


def test_pasted_distractors_change_search_crops_only(tmp_path):
    plain = _trainer(tmp_path, out="plain")
    pasted = _trainer(tmp_path, out="pasted", data={**_config(tmp_path)["data"], "paste_prob": 1.0})
    changed = 0
    for i in range(12):
        a, b = plain.samples[i], pasted.samples[i]
        np.testing.assert_array_equal(a.templates, b.templates)
        np.testing.assert_array_equal(a.search_box, b.search_box)  # the label stays our target's
        changed += not np.array_equal(a.search, b.search)
    assert changed >= 6
    assert plain.val_samples is not None and pasted.val_samples is not None
    np.testing.assert_array_equal(plain.val_samples[0].search, pasted.val_samples[0].search)


def test_validation_draws_do_not_depend_on_the_run_seed(tmp_path):
    def run(seed: int, out: str) -> Trainer:
        rt = {**_config(tmp_path)["runtime"], "seed": seed}
        return _trainer(tmp_path, out=out, runtime=rt)

    a, b = run(1, "a"), run(2, "b")
    assert a.val_samples is not None and b.val_samples is not None
    base = VAL_EPOCH * EPOCH_STRIDE
    for i in range(4):
        np.testing.assert_array_equal(a.val_samples[base + i].search, b.val_samples[base + i].search)
    assert not np.array_equal(a.samples[0].search, b.samples[0].search)
    other = _trainer(tmp_path, out="c", val={**_config(tmp_path)["val"], "seed": 5})
    assert other.val_samples is not None
    assert not np.array_equal(a.val_samples[base].search, other.val_samples[base].search)


def test_init_loads_weights_and_opens_the_fusion_gate(tmp_path):
    first = _trainer(tmp_path, out="first")
    first.run(max_steps=1)
    first.save_checkpoint()
    second = _trainer(
        tmp_path, out="second", init={"checkpoint": str(tmp_path / "first" / CHECKPOINT), "fusion_gate": 0.5}
    )
    a, b = first.model.state_dict(), second.model.state_dict()
    assert float(b["fusion.block.modulation.gamma"]) == 0.5
    assert all(torch.equal(a[k], b[k]) for k in a if not k.endswith("fusion.block.modulation.gamma"))
    assert second.global_step == 0  # weights only: the schedule starts afresh


def test_validation_reports_template_reliance(tmp_path):
    val = _trainer(tmp_path).validate()
    assert val is not None and set(val) == {"loss", "iou", "sr50", "iou_swapped", "score_on", "score_off"}
    assert all(0.0 <= val[k] <= 1.0 for k in ("iou_swapped", "score_on", "score_off"))


def test_partial_init_takes_only_matching_tensors(tmp_path):
    first = _trainer(tmp_path, out="first")
    first.save_checkpoint()
    other = {**TINY_MODEL, "backbone": {"name": "mobilenet_v2", "pretrained": None, "frozen_bn": True}}
    model = tmp_path / "mnv2.yaml"
    model.write_text(yaml.safe_dump(other))
    init = {"checkpoint": str(tmp_path / "first" / CHECKPOINT), "partial": True}
    second = _trainer(tmp_path, out="second", model=str(model), init=init)
    a, b = first.model.state_dict(), second.model.state_dict()
    shared = [k for k in b if k.startswith(("tpn.", "fusion.", "head."))]
    assert shared and all(torch.equal(a[k], b[k]) for k in shared)
    fresh = [k for k in b if k.startswith(("backbone.", "bottleneck."))]
    assert any(k not in a or a[k].shape != b[k].shape for k in fresh)
    with pytest.raises(RuntimeError):  # a strict load of another backbone fails loudly
        _trainer(tmp_path, out="third", model=str(model), init={**init, "partial": False})


def test_init_from_shipped_safetensors(tmp_path):
    from tracker.model.weights import save_weights

    first = _trainer(tmp_path, out="first")
    with torch.no_grad():  # weights unlike any fresh init (both runs seed their init alike)
        for p in first.model.parameters():
            p.add_(0.5)
    weights = tmp_path / "w.safetensors"
    save_weights(first.model, weights, dtype=torch.float16)
    second = _trainer(tmp_path, out="second", init={"checkpoint": str(weights)})
    a, b = first.model.state_dict(), second.model.state_dict()
    assert all(torch.allclose(a[k].float(), b[k].float(), atol=1e-2) for k in a)


def _clean_of(tmp_path: Path, forbidden: Path, **over) -> dict:
    """A run on another data root that declares ``forbidden`` (the first runs' data) off limits."""
    other = tmp_path / "data2"
    if not other.exists():
        fixtures.write_local_images(other, names=("seqA", "seqB", "seqC"), n=30)
    cfg = _config(tmp_path, **over)
    cfg["data"] = {**cfg["data"], "forbidden_roots": [str(forbidden)]}
    cfg["data"]["datasets"] = [{**cfg["data"]["datasets"][0], "root": str(other)}]
    cfg["val"] = {**cfg["val"], "datasets": [{**cfg["val"]["datasets"][0], "root": str(other)}]}
    return cfg


def test_starting_weights_that_saw_a_forbidden_folder_are_refused_down_the_chain(tmp_path):
    """A checkpoint records what it and the runs it started from trained on; a run refuses
    starting weights that saw one of its forbidden folders, even through a clean run in between
    and an export to safetensors (before, only the run's own dataset roots were checked)."""
    from tracker.train.export import export

    first = _trainer(tmp_path, out="first")  # trains on tmp_path/data
    first.save_checkpoint()
    middle = _trainer(tmp_path, out="middle", init={"checkpoint": str(tmp_path / "first" / CHECKPOINT)})
    middle.save_checkpoint()  # its own data is the same root: nothing forbidden for it
    weights, _ = export(tmp_path / "middle" / CHECKPOINT, "middle", out_dir=tmp_path / "exp")
    for source in (tmp_path / "first" / CHECKPOINT, tmp_path / "middle" / CHECKPOINT, weights):
        cfg = _clean_of(tmp_path, tmp_path / "data", init={"checkpoint": str(source)})
        with pytest.raises(ValueError, match="was trained on .*data"):
            Trainer(train_config_from_dict(cfg), out_dir=tmp_path / "refused")
    clean = _clean_of(tmp_path, tmp_path / "elsewhere", init={"checkpoint": str(weights)})
    later = Trainer(train_config_from_dict(clean), out_dir=tmp_path / "later")
    roots = {str((tmp_path / name).resolve()) for name in ("data", "data2")}
    assert later.data_roots == sorted(roots)


def test_weights_without_a_data_record_stay_unknown_down_the_chain(tmp_path):
    """A run from weights that record no training data (the shipped ones predate the record) is
    recorded as of unknown lineage, and so is its export: before, it exported an empty list, which
    the next generation read as clean."""
    from tracker.model.weights import save_weights
    from tracker.train.export import export
    from tracker.train.lineage import UNKNOWN_ROOT, roots_of_weights

    first = _trainer(tmp_path, out="first")
    plain = tmp_path / "plain.safetensors"
    save_weights(first.model, plain)  # no data record in its metadata
    second = _trainer(tmp_path, out="second", init={"checkpoint": str(plain)})
    assert UNKNOWN_ROOT in second.data_roots
    second.save_checkpoint()
    weights, _ = export(tmp_path / "second" / CHECKPOINT, "second", out_dir=tmp_path / "exp")
    assert UNKNOWN_ROOT in (roots_of_weights(weights) or [])
    third = _trainer(tmp_path, out="third", init={"checkpoint": str(weights)})
    assert UNKNOWN_ROOT in third.data_roots


def test_augment_probabilities_are_validated(tmp_path):
    with pytest.raises(TrainConfigError, match="augment"):
        train_config_from_dict(_config(tmp_path, augment={"channel_shuffle_prob": 1.5}))


def test_permute_channels_moves_colours_exactly():
    rgb = np.zeros((1, 3, 2, 2), dtype=np.float32)
    rgb[0, 0] = 1.0  # pure red
    crops = (rgb - IMAGENET_MEAN[:, None, None]) / IMAGENET_STD[:, None, None]
    out = (
        permute_channels(crops, np.array([2, 0, 1])) * IMAGENET_STD[:, None, None]
        + IMAGENET_MEAN[:, None, None]
    )
    np.testing.assert_allclose(out[0, :, 0, 0], [0.0, 1.0, 0.0], atol=1e-6)  # red is now in green
    np.testing.assert_allclose(permute_channels(crops, np.arange(3)), crops, atol=1e-6)


def test_channel_shuffle_permutes_every_crop_of_a_sample_alike(tmp_path):
    data = {**_config(tmp_path)["data"], "distractor_prob": 0.5}
    plain = _trainer(tmp_path, out="plain", data=data)
    shuffled = _trainer(tmp_path, out="shuffled", data=data, augment={"channel_shuffle_prob": 1.0})
    orders = [np.array(p) for p in itertools.permutations(range(3))]
    moved = 0
    for i in range(12):
        a, b = plain.samples[i], shuffled.samples[i]
        np.testing.assert_array_equal(a.search_box, b.search_box)  # same draws up to the permutation
        match = [
            o
            for o in orders
            if np.allclose(permute_channels(a.templates, o), b.templates, atol=1e-5)
            and np.allclose(permute_channels(a.search, o), b.search, atol=1e-5)
        ]
        assert match, f"sample {i}: templates and search were not permuted alike"
        moved += not (match[0] == np.arange(3)).all()
    assert moved >= 6  # 5 of the 6 orders move the colours
    assert plain.val_samples is not None and shuffled.val_samples is not None
    np.testing.assert_array_equal(plain.val_samples[0].search, shuffled.val_samples[0].search)


def test_a_run_resumed_on_another_number_of_ranks_goes_on_from_the_same_sample(tmp_path):
    """Step j covers items [j·B·W, (j+1)·B·W): resuming step 1 of a 2-rank run on one rank
    restarted at item B instead of 2B, so a block of the epoch was trained twice (and from 1 to 2
    ranks one was skipped); the checkpoint did not record the world size."""
    tr = _trainer(tmp_path)
    tr.run(max_steps=1)
    path = tr.save_checkpoint()
    state = torch.load(path, weights_only=False)
    assert state["world"] == 1
    state["world"] = 2  # as saved by a 2-rank run after its first step
    torch.save(state, path)
    resumed = _trainer(tmp_path, resume=True)
    assert resumed.step_in_epoch == 2


def test_the_always_frozen_stem_keeps_its_bn_statistics_with_the_backbone_trained(tmp_path, monkeypatch):
    """conv1 is never trained, but with ``frozen_bn: false`` and the backbone trained its BN
    running statistics had drifted with every step."""
    monkeypatch.setitem(TINY_MODEL, "backbone", {**TINY_MODEL["backbone"], "frozen_bn": False})
    phase = {
        "start_epoch": 0,
        "template_size": 32,
        "search_size": 64,
        "batch_size": 4,
        "freeze_backbone": False,
    }
    tr = _trainer(tmp_path, epochs=1, samples_per_epoch=8, phases=[phase])
    before = {k: v.clone() for k, v in tr.model.state_dict().items() if k.startswith("backbone.")}
    tr.run(max_steps=2)
    after = tr.model.state_dict()
    stem = [k for k in before if k.startswith("backbone.conv1.") and "running_" in k]
    assert stem and all(torch.equal(before[k], after[k]) for k in stem)
    trained = [k for k in before if "running_mean" in k and not k.startswith("backbone.conv1.")]
    assert any(not torch.equal(before[k], after[k]) for k in trained)  # the rest does learn its statistics


def test_an_unknown_device_is_refused_when_the_config_is_read() -> None:
    """``runtime.device=gpu`` was accepted and failed in torch.device when training started."""
    preset = Path(__file__).resolve().parents[2] / "configs" / "train" / "local.yaml"
    with pytest.raises(TrainConfigError, match="runtime.device must be auto, cpu, cuda or cuda:N"):
        load_train_config(preset, ["runtime.device=gpu"])
    assert load_train_config(preset, ["runtime.device=cuda:1"]).runtime.device == "cuda:1"
