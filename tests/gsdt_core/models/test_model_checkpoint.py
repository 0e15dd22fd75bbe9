from pathlib import Path

import pytest
import torch

from gsdt_core.config import light_config, official_config
from gsdt_core.models.checkpoint import CheckpointError, load_checkpoint, ours_to_official, save_checkpoint
from gsdt_core.models.factory import build_model

from model_helpers import official_key_shapes


def _fabricated(prefix: str) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    out = {}
    for key, shape in official_key_shapes().items():
        if key.endswith("num_batches_tracked"):
            out[prefix + key] = torch.tensor(7, dtype=torch.int64)
        else:
            out[prefix + key] = torch.randn(shape, generator=g) if shape else torch.randn((), generator=g)
    return out


@pytest.mark.parametrize("prefix", ["module.model.", "model.", ""])
def test_released_checkpoint_from_the_key_list_loads_strictly(tmp_path: Path, prefix: str) -> None:
    state = _fabricated(prefix)
    # The two known leftovers of the released training code are skipped and reported.
    state[prefix + "base.fc.weight"] = torch.randn(1000, 512, 1, 1)
    state[prefix + "base.fc.bias"] = torch.randn(1000)
    state["loss.s_det"] = torch.randn(1)
    state["loss.classifier.weight"] = torch.randn(10, 512)
    path = tmp_path / "gsdt.pth"
    torch.save({"epoch": 30, "state_dict": state}, path)
    model, report = load_checkpoint(path)
    assert report.source_format == "released-gsdt" and report.config.name == "gsdt-official"
    assert report.skipped == ["base.fc.bias", "base.fc.weight", "loss.classifier.weight", "loss.s_det"]
    sd = model.state_dict()
    torch.testing.assert_close(sd["backbone.base.base_layer.0.weight"], state[prefix + "base.base_layer.0.weight"])
    torch.testing.assert_close(sd["heads.0.hm.2.bias"], state[prefix + "hm_0.2.bias"])
    torch.testing.assert_close(sd["heads.1.id.2.weight"], state[prefix + "id.2.weight"])
    torch.testing.assert_close(sd["gnn.0.beta"], state[prefix + "gnn.0.beta"])
    assert len(sd) == len(official_key_shapes())


def test_missing_key_wrong_shape_and_unknown_key_fail_naming_them(tmp_path: Path) -> None:
    state = _fabricated("module.model.")
    del state["module.model.ida_up.node_2.conv.bias"]
    state["module.model.wh.2.weight"] = torch.randn(4, 256, 1, 1)
    torch.save({"epoch": 1, "state_dict": state}, tmp_path / "bad.pth")
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(tmp_path / "bad.pth")
    msg = str(err.value)
    assert "missing keys (1): module.model.ida_up.node_2.conv.bias (ours: backbone.ida_up.node_2.conv.bias)" in msg
    assert "module.model.wh.2.weight (ours: heads.1.wh.2.weight): checkpoint 4x256x1x1, model 2x256x1x1" in msg

    state = _fabricated("")
    state["gnn.0.lin_rel.weight"] = torch.randn(64, 64)
    torch.save({"epoch": 1, "state_dict": state}, tmp_path / "extra.pth")
    with pytest.raises(CheckpointError, match=r"unexpected keys \(1\): gnn.0.lin_rel.weight"):
        load_checkpoint(tmp_path / "extra.pth")


def test_our_checkpoint_carries_its_configuration(tmp_path: Path) -> None:
    cfg = official_config().replace(neck="conv", num_gnn_layers=2, gnn_type="GraphConv", name="mine")
    model = build_model(cfg)
    save_checkpoint(model, tmp_path / "ours.pt")
    loaded, report = load_checkpoint(tmp_path / "ours.pt")
    assert report.config == cfg and loaded.config == cfg
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])


@pytest.mark.parametrize("prefix", ["module.model.", ""])
def test_checkpoint_that_does_not_fit_names_keys_as_the_checkpoint_spells_them(
    tmp_path: Path, prefix: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """A released-layout state dict of the real model with one key removed and one shape changed."""
    from service.cli import main

    cfg = official_config()
    model = build_model(cfg)
    state = {prefix + ours_to_official(k, cfg.num_gnn_layers): v for k, v in model.state_dict().items()}
    official = official_key_shapes()  # the released code's own names and shapes
    assert {k[len(prefix):]: tuple(v.shape) for k, v in state.items()} == official
    del state[prefix + "hm_0.2.bias"]
    state[prefix + "reg.2.weight"] = torch.zeros(3, *state[prefix + "reg.2.weight"].shape[1:])
    state[prefix + "hm_0.9.weight"] = torch.zeros(1)
    path = tmp_path / "gsdt_mot17.pth"
    torch.save({"epoch": 30, "state_dict": state}, path)
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path)
    msg = str(err.value)
    assert f"missing keys (1): {prefix}hm_0.2.bias (ours: heads.0.hm.2.bias)" in msg
    assert f"unexpected keys (1): {prefix}hm_0.9.weight (ours: heads.0.hm.9.weight)" in msg
    assert f"shape mismatches (1): {prefix}reg.2.weight (ours: heads.1.reg.2.weight): checkpoint 3x256x1x1, " \
        "model 2x256x1x1" in msg

    assert main(["info", "--weights", str(path)]) == 2  # the command line says the same, exit code 2
    err_text = capsys.readouterr().err
    assert f"{prefix}hm_0.2.bias (ours: heads.0.hm.2.bias)" in err_text and str(path) in err_text


@pytest.mark.parametrize("content", [b"hello\n", b"\x00not a torch file" * 10, b""])
def test_a_file_that_is_not_a_checkpoint_is_a_clear_error(tmp_path: Path, content: bytes) -> None:
    """Text, random bytes or an empty file: torch.load raises KeyError / UnpicklingError / EOFError on them."""
    from service.cli import main

    path = tmp_path / "weights.pt"
    path.write_bytes(content)
    with pytest.raises(CheckpointError, match=r"weights\.pt: expected a PyTorch checkpoint .*could not read it"):
        load_checkpoint(path)
    truncated = tmp_path / "truncated.pt"
    save_checkpoint(build_model(light_config()), truncated)
    truncated.write_bytes(truncated.read_bytes()[:4096])
    with pytest.raises(CheckpointError, match="could not read it"):
        load_checkpoint(truncated)
    assert main(["info", "--weights", str(path)]) == 2  # the command line: one line, exit code 2
