"""Checkpoints and ONNX files: read safely, and refused when made on a retired hand template."""

from __future__ import annotations

import os

import onnx
import pytest

torch = pytest.importorskip("torch")


class _Payload:
    def __reduce__(self):
        return (os.system, ("echo pwned > /dev/null",))


def _retag(src, dst, template_id: str) -> None:
    ck = torch.load(src, map_location="cpu", weights_only=True)
    ck["template_id"] = template_id
    torch.save(ck, dst)


def test_checkpoint_with_code_is_refused_and_not_run(tmp_path, small_export, monkeypatch):
    from direg3d.train.checkpoint import load_checkpoint

    ck = torch.load(small_export["checkpoint"], map_location="cpu", weights_only=True)
    ck["note"] = _Payload()
    evil = tmp_path / "evil.pt"
    torch.save(ck, evil)
    ran = []
    monkeypatch.setattr(os, "system", lambda cmd: ran.append(cmd))
    with pytest.raises(ValueError, match="weights_only=True"):
        load_checkpoint(evil)
    assert ran == []


def test_retired_template_checkpoint_refused_but_usable_for_fine_tuning(tmp_path, small_export):
    from direg3d.train.checkpoint import load_checkpoint

    old = tmp_path / "v1.pt"
    _retag(small_export["checkpoint"], old, "direg3d-builtin-hand-v1")
    with pytest.raises(ValueError, match="hand template 'direg3d-builtin-hand-v1'.*left hand"):
        load_checkpoint(old)
    net, _, _ = load_checkpoint(old, weights_only_init=True)
    ref = small_export["net"]
    # the learnt weights come over; the hand's constants are the current hand's
    for (name, p), (_, q) in zip(net.named_parameters(), ref.named_parameters(), strict=True):
        assert torch.equal(p, q), name
    assert net.layer.template_id == ref.layer.template_id


def test_retired_template_onnx_refused(tmp_path, small_export):
    import json

    from direg3d.runtime.session import ModelSession

    model = onnx.load(small_export["fp32"])
    for prop in model.metadata_props:
        if prop.key == "contract":
            prop.value = json.dumps(
                {**json.loads(prop.value), "hand_template_id": "direg3d-builtin-hand-v1"}
            )
    path = tmp_path / "v1.onnx"
    onnx.save(model, path)
    with pytest.raises(ValueError, match="retired"):
        ModelSession(path)
    ModelSession(small_export["fp32"])  # the current hand's loads
