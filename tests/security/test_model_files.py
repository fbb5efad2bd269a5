"""Model files: weights load from safetensors only (a pickle is refused without being executed) and
their SHA-256 must match the model card (``tracker.model.weights``)."""

from __future__ import annotations

import logging
import pickle

import pytest
import torch

import tracker.model.weights as weights
from tracker.model import ModelConfig, build_model
from tracker.model.weights import WeightsError, card_sha256, load_default_model, load_model, save_weights


class _Payload:
    """Unpickling this writes a marker file: the proof that a loader executed pickle code."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):  # type: ignore[no-untyped-def]
        return (open, (self.marker, "w"))


@pytest.fixture(scope="module")
def small_model():  # type: ignore[no-untyped-def]
    torch.manual_seed(0)
    return build_model(ModelConfig()).eval()


def _ship(folder, model, *, card: str | None = None, tamper: bool = False):  # type: ignore[no-untyped-def]
    """tracker/weights layout in ``folder``: DEFAULT, m.safetensors and its card m.md."""
    path = folder / "m.safetensors"
    digest = save_weights(model, path)
    (folder / "DEFAULT").write_text("m\n")
    (folder / "m.md").write_text(card if card is not None else f"# m\n\nSHA-256: {digest}\n")
    if tamper:
        data = bytearray(path.read_bytes())
        data[-100] ^= 0x01  # one bit of one weight
        path.write_bytes(bytes(data))
    return path, digest


@pytest.mark.parametrize("suffix", [".pt", ".pth", ".safetensors"])
def test_pickle_offered_as_weights_is_refused_and_not_executed(tmp_path, suffix) -> None:
    live = tmp_path / "live"
    pickle.loads(pickle.dumps(_Payload(str(live)))).close()
    assert live.exists()  # the payload works: unpickling it runs code
    marker = tmp_path / "pwned"
    path = tmp_path / f"evil{suffix}"
    torch.save({"state": _Payload(str(marker))}, path)  # a torch checkpoint is a zip of pickles
    with pytest.raises(Exception) as info:
        load_model(path)
    assert not isinstance(info.value, AssertionError)
    assert not marker.exists()
    raw = tmp_path / f"raw{suffix}"
    raw.write_bytes(pickle.dumps(_Payload(str(marker))))
    with pytest.raises(Exception):  # noqa: B017 (any refusal will do; what matters is no execution)
        load_model(raw)
    assert not marker.exists()


def test_tampered_weights_fail_the_card_sha(tmp_path, monkeypatch, small_model) -> None:
    path, digest = _ship(tmp_path, small_model, tamper=True)
    monkeypatch.setattr(weights, "WEIGHTS_DIR", tmp_path)
    with pytest.raises(ValueError, match=f"does not match the expected {digest}"):
        load_default_model()
    with pytest.raises(ValueError, match="SHA-256"):
        load_model(path, digest)


def test_card_without_sha_is_refused(tmp_path, monkeypatch, small_model) -> None:
    _ship(tmp_path, small_model, card="# m\n\nno checksum here\n")
    monkeypatch.setattr(weights, "WEIGHTS_DIR", tmp_path)
    with pytest.raises(ValueError, match="has no 'SHA-256: <hex>' line"):
        load_default_model()
    with pytest.raises(ValueError):
        card_sha256(tmp_path / "m.md")


def test_intact_weights_with_matching_card_load(tmp_path, monkeypatch, small_model) -> None:
    _, digest = _ship(tmp_path, small_model)
    monkeypatch.setattr(weights, "WEIGHTS_DIR", tmp_path)
    model, _ = load_default_model()
    assert card_sha256(tmp_path / "m.md") == digest
    ref = {k: v.to(torch.float16) for k, v in small_model.state_dict().items() if v.is_floating_point()}
    loaded = model.state_dict()
    assert all(torch.equal(loaded[k].to(torch.float16), v) for k, v in ref.items())


def test_a_card_cannot_vouch_for_a_different_file(tmp_path, monkeypatch, small_model) -> None:
    """Swapping in other (validly formatted) weights without updating the card is caught."""
    _ship(tmp_path, small_model)
    torch.manual_seed(1)
    other = build_model(ModelConfig()).eval()
    save_weights(other, tmp_path / "m.safetensors")
    monkeypatch.setattr(weights, "WEIGHTS_DIR", tmp_path)
    with pytest.raises(ValueError, match="does not match"):
        load_default_model()


def test_weights_swapped_after_their_check_are_not_loaded(tmp_path, monkeypatch, small_model) -> None:
    """The bytes whose SHA-256 matched the card are the bytes loaded: a file swapped in right after
    the check (a second open of the path) must not get past it."""
    path, _ = _ship(tmp_path, small_model)
    torch.manual_seed(1)
    other = tmp_path / "other.safetensors"
    save_weights(build_model(ModelConfig()).eval(), other)
    real_sha256 = weights.hashlib.sha256

    class SwapAfterDigest:
        def __init__(self, data: bytes = b"") -> None:
            self._h = real_sha256(data)

        def update(self, data: bytes) -> None:
            self._h.update(data)

        def hexdigest(self) -> str:
            digest = self._h.hexdigest()
            other.replace(path)  # the attacker's file lands the moment the check is done
            return digest

    monkeypatch.setattr(weights.hashlib, "sha256", SwapAfterDigest)
    model, _ = load_model(path)
    ref = {k: v.to(torch.float16) for k, v in small_model.state_dict().items()}
    assert all(torch.equal(v.to(torch.float16), ref[k]) for k, v in model.state_dict().items())


def test_a_file_that_is_not_safetensors_is_refused_clearly(tmp_path) -> None:
    path = tmp_path / "junk.safetensors"
    path.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00not json at all")
    with pytest.raises(WeightsError, match="is not a safetensors weights file"):
        load_model(path)


# -- weights given by path (tracker.weights=FILE, --weights): the card beside them is checked ---------
def test_weights_by_path_are_checked_against_the_card_beside_them(tmp_path, small_model) -> None:
    path, digest = _ship(tmp_path, small_model, tamper=True)
    with pytest.raises(WeightsError, match=f"does not match the expected {digest} of its model card"):
        load_model(path)  # before: loaded without a look at the card


def test_weights_by_path_with_a_matching_card_load(tmp_path, small_model, caplog) -> None:
    path, _ = _ship(tmp_path, small_model)
    with caplog.at_level(logging.INFO, logger="tracker.model.weights"):
        model, _ = load_model(path)
    assert "matches its model card m.md" in caplog.text and "UNVERIFIED" not in caplog.text
    assert sum(p.numel() for p in model.parameters()) > 0


def test_weights_by_path_with_a_card_without_sha_are_refused(tmp_path, small_model) -> None:
    path, _ = _ship(tmp_path, small_model, card="# m\n\nnotes, no checksum\n")
    with pytest.raises(WeightsError, match="has no 'SHA-256: <hex>' line"):
        load_model(path)


def test_weights_by_path_with_a_card_that_is_not_text_are_refused(tmp_path, small_model) -> None:
    path, _ = _ship(tmp_path, small_model)
    path.with_suffix(".md").write_bytes(b"\xff\xfe SHA-256 \x00\x81")
    with pytest.raises(WeightsError, match="is not UTF-8 text"):
        load_model(path)


def test_weights_by_path_without_a_card_load_unverified(tmp_path, small_model, caplog) -> None:
    path = tmp_path / "mine.safetensors"
    digest = save_weights(small_model, path)
    with caplog.at_level(logging.WARNING, logger="tracker.model.weights"):
        load_model(path)
    assert "UNVERIFIED" in caplog.text and digest in caplog.text and "mine.md" in caplog.text


def test_companion_run_stops_on_weights_that_fail_their_card(tmp_path, small_model, capsys) -> None:
    from companion.cli import main

    path, _ = _ship(tmp_path, small_model, tamper=True)
    args = ["run", "camera.source=0", "mavlink.url=udpin:127.0.0.1:9", f"tracker.weights={path}"]
    assert main(args) == 2  # a file to mend, not worth a service restart
    err = capsys.readouterr().err
    assert err.startswith("config error: ") and "model card" in err and "Traceback" not in err
