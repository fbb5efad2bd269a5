"""A weights file that does not fit its own config, or holds unusable numbers, is refused with
WeightsError (a clean config error in the CLIs), never a traceback or a silently broken network."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

import tracker.model.weights as weights
from tracker.model import ModelConfig, build_model
from tracker.model.tsiamtpn import TSiamTPN
from tracker.model.weights import WeightsError, load_model, save_weights


@pytest.fixture(scope="module")
def saved(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """The tensors and metadata of a freshly saved (fp16) network."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("w") / "m.safetensors"
    save_weights(build_model(ModelConfig()).eval(), path)
    data = path.read_bytes()
    header = json.loads(data[8 : 8 + int.from_bytes(data[:8], "little")])
    return load_file(str(path)), header["__metadata__"]


def _write(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str]) -> Path:
    save_file(tensors, str(path), metadata=metadata)
    return path


def test_an_intact_file_loads(saved, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    tensors, meta = saved
    model, cfg = load_model(_write(tmp_path / "m.safetensors", tensors, meta))
    assert cfg == ModelConfig()
    for k, v in model.state_dict().items():
        torch.testing.assert_close(v, tensors[k].to(v.dtype), msg=k)


def _first_float(tensors: dict[str, torch.Tensor]) -> str:
    return next(k for k, v in tensors.items() if v.is_floating_point() and v.numel() > 10)


@pytest.mark.parametrize(
    ("case", "match"),
    [
        ("shape", r"mismatched backbone\.conv1\.0\.weight torch\.float16 \(3, 3\)"),
        ("extra", "unexpected extra.weight"),
        ("missing", r"missing head\.\S+, head\.\S+, head\.\S+ \(\+\d+ more\)"),
        ("integer", r"mismatched backbone\.conv1\.0\.weight torch\.int32"),
    ],
)
def test_tensors_that_do_not_fit_the_config_are_refused_by_name(
    saved,  # type: ignore[no-untyped-def]
    tmp_path: Path,
    case: str,
    match: str,
) -> None:
    """These raised RuntimeError from load_state_dict, or (an integer tensor in a float weight)
    loaded silently as other numbers."""
    tensors, meta = saved
    state = dict(tensors)
    k = _first_float(state)
    assert k == "backbone.conv1.0.weight"
    if case == "shape":
        state[k] = torch.zeros(3, 3, dtype=torch.float16)
    elif case == "extra":
        state["extra.weight"] = torch.zeros(2)
    elif case == "missing":
        state = {n: v for n, v in state.items() if not n.startswith("head.")}
    else:
        state[k] = (state[k] * 100).to(torch.int32)
    with pytest.raises(WeightsError, match=match):
        load_model(_write(tmp_path / "m.safetensors", state, meta))


@pytest.mark.parametrize(
    ("config", "match"),
    [
        ("{not json", "Expecting property name"),
        ("[1, 2]", "must be a mapping"),
        (json.dumps({"dim": 7}), "dim must be"),
        ("[" * 100_000, "recursion"),
    ],
)
def test_an_unusable_config_in_the_metadata_is_refused(
    saved,  # type: ignore[no-untyped-def]
    tmp_path: Path,
    config: str,
    match: str,
) -> None:
    tensors, meta = saved
    with pytest.raises(WeightsError, match=f"model config in its metadata is unusable: .*{match}"):
        load_model(_write(tmp_path / "m.safetensors", tensors, {**meta, "config": config}))


def test_a_config_claiming_a_larger_network_is_refused_before_that_network_exists(
    saved,  # type: ignore[no-untyped-def]
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The network was built from the file's config before any tensor was compared: a 16 MB file
    claiming dim=8192 allocated ~40 GiB. Here dim=384, and no network may be built off the meta
    device."""
    tensors, meta = saved
    built: list[torch.device] = []

    def spy(cfg: ModelConfig) -> TSiamTPN:
        model = TSiamTPN(cfg)
        built.append(next(model.parameters()).device)
        return model

    monkeypatch.setattr(weights, "TSiamTPN", spy)
    config = {**json.loads(meta["config"]), "dim": 384}
    path = _write(tmp_path / "m.safetensors", tensors, {**meta, "config": json.dumps(config)})
    with pytest.raises(WeightsError, match="do not fit its model config: mismatched"):
        load_model(path)
    assert built == [torch.device("meta")]


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_weights_are_refused(saved, tmp_path: Path, value: float) -> None:  # type: ignore[no-untyped-def]
    """save_weights refuses them; a file holding them used to load and pass its SHA check."""
    tensors, meta = saved
    state = dict(tensors)
    k = _first_float(state)
    state[k] = state[k].clone()
    state[k].view(-1)[5] = value
    with pytest.raises(WeightsError, match=f"non-finite values: {k}"):
        load_model(_write(tmp_path / "m.safetensors", state, meta))


def test_a_deeply_nested_header_is_refused(tmp_path: Path) -> None:
    """Python's json recursed into it (RecursionError); safetensors' parser now reads it first."""
    header = b"[" * 200_000
    path = tmp_path / "deep.safetensors"
    path.write_bytes(len(header).to_bytes(8, "little") + header + b"\0" * 8)
    with pytest.raises(WeightsError, match="is not a safetensors weights file"):
        load_model(path)
