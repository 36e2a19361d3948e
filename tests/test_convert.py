"""convert.py: name mapping, the CLI end to end (torchvision and DETR layouts), head
re-initialisation, and clear errors for bad checkpoints."""

from __future__ import annotations

import argparse
import pathlib
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_position import torch_sine
from test_resnet import make_torch_resnet, rel_err, torch_features
from test_transformer import make_torch_layers

from transpose_jax import convert
from transpose_jax.models.detector import TransPose
from transpose_jax.models.resnet import ResNet

torch = pytest.importorskip("torch", reason="convert needs torch (the convert extra)")

# the DETR-layout test checkpoint: ResNet-18/8, d 32, 4 heads, 1 + 2 layers, FFN 64, 3 classes, 5 q
DETR = dict(
    num_classes=3, num_queries=5, num_heads=4, backbone_depth=18, backbone_width=8, d_model=32,
    num_encoder_layers=1, num_decoder_layers=2, ffn_dim=64,
)  # fmt: skip


def make_torch_detr(seed: int = 0):
    """A DETR in plain torch with DETR's module names, random weights, eval mode. ``forward``
    (unpadded images, NHWC numpy) returns ``(logits, boxes)``, each ``[L, B, Q, ...]``."""
    nn = torch.nn
    torch_enc, torch_dec = make_torch_layers()
    d, c = DETR["d_model"], DETR["num_classes"]

    class TorchDETR(nn.Module):
        def __init__(self):
            super().__init__()
            body = make_torch_resnet(18, 8, seed=seed)
            del body.fc  # DETR's IntermediateLayerGetter keeps no classifier
            joiner = nn.Module()
            joiner.body = body
            self.backbone = nn.ModuleList([joiner])
            self.input_proj = nn.Conv2d(64, d, 1)
            self.transformer = nn.Module()
            self.transformer.encoder = nn.Module()
            self.transformer.encoder.layers = nn.ModuleList([torch_enc(d, 4, 64, False)])
            self.transformer.decoder = nn.Module()
            self.transformer.decoder.layers = nn.ModuleList(
                [torch_dec(d, 4, 64, False) for _ in range(2)]
            )
            self.transformer.decoder.norm = nn.LayerNorm(d)
            self.query_embed = nn.Embedding(DETR["num_queries"], d)
            self.class_embed = nn.Linear(d, c + 1)
            self.bbox_embed = nn.Module()
            self.bbox_embed.layers = nn.ModuleList(
                [nn.Linear(d, d), nn.Linear(d, d), nn.Linear(d, 4)]
            )

        @torch.no_grad()
        def forward(self, image):
            x = torch.from_numpy(image.transpose(0, 3, 1, 2).copy())
            src = self.input_proj(self.backbone[0].body(x)["C5"])  # [B, d, h, w]
            b, _, h, w = src.shape
            pos = torch.from_numpy(torch_sine(np.ones((b, h, w), bool), d // 2))
            src = src.flatten(2).permute(2, 0, 1)  # [hw, B, d]
            pos = pos.reshape(b, h * w, d).permute(1, 0, 2)
            memory = src
            for layer in self.transformer.encoder.layers:
                memory = layer(memory, pos, None)
            query_pos = self.query_embed.weight[:, None].repeat(1, b, 1)
            tgt, hs = torch.zeros_like(query_pos), []
            for layer in self.transformer.decoder.layers:
                tgt = layer(tgt, memory, pos, query_pos, None)
                hs.append(self.transformer.decoder.norm(tgt))
            hs = torch.stack(hs).transpose(1, 2)  # [L, B, Q, d]
            box = hs
            for i, layer in enumerate(self.bbox_embed.layers):
                box = layer(box) if i == 2 else torch.relu(layer(box))
            return self.class_embed(hs).numpy(), torch.sigmoid(box).numpy()

    torch.manual_seed(seed)
    model = TorchDETR().eval()
    with torch.no_grad():
        for name, p in model.transformer.named_parameters():
            if "norm" in name:
                p.copy_(torch.randn(p.shape) * 0.3 + ("weight" in name))
    return model


def detr_state(model) -> dict[str, np.ndarray]:
    return {k: v.numpy() for k, v in model.state_dict().items()}


def zeros_reference(**kwargs):
    """TransPose variables as zeros, shaped by eval_shape (no compile)."""
    image = jnp.zeros((1, 32, 32, 3))
    shapes = jax.eval_shape(TransPose(**kwargs).init, jax.random.key(0), image)
    return jax.tree.map(lambda s: np.zeros(s.shape, np.float32), shapes)


@pytest.fixture(scope="module")
def torch_detr():
    return make_torch_detr()


def test_torch_key_mapping():
    assert convert.torch_key(("params", "layer1_0", "downsample_0", "kernel")) == (
        "layer1.0.downsample.0.weight", None,
    )  # fmt: skip
    assert convert.torch_key(("batch_stats", "bn1", "var")) == ("bn1.running_var", None)
    key = ("params", "backbone", "conv1", "kernel")
    assert convert.torch_key(key, {"backbone": "backbone.0.body."})[0] == (
        "backbone.0.body.conv1.weight"
    )
    qkv = ("params", "transformer", "decoder", "layers_1", "multihead_attn", "v_proj", "bias")
    assert convert.torch_key(qkv) == ("transformer.decoder.layers.1.multihead_attn.in_proj_bias", 2)
    assert convert.torch_key(("params", "query_embed", "embedding")) == ("query_embed.weight", None)
    assert convert.torch_key(("params", "decoder", "norm", "scale"))[0] == "decoder.norm.weight"


def test_cli_converts_a_torchvision_resnet(tmp_path):
    tmodel = make_torch_resnet(18, 8, seed=3)
    torch.save(tmodel.state_dict(), tmp_path / "resnet18.pth")
    assert convert.main([str(tmp_path / "resnet18.pth"), str(tmp_path / "out")]) == 0
    variables, meta = convert.load_variables(tmp_path / "out")
    assert meta["model"] == "ResNet" and meta["layout"] == "torchvision"
    assert meta["kwargs"] == dict(depth=18, width=8, dilation=False)
    image = np.random.default_rng(3).normal(size=(1, 64, 64, 3)).astype(np.float32)
    ours = jax.jit(ResNet(**meta["kwargs"]).apply)(variables, image)
    assert rel_err(ours["C5"], torch_features(tmodel, image)["C5"]) < 1e-4
    with pytest.raises(SystemExit) as info:
        convert.main([str(tmp_path / "resnet18.pth"), str(tmp_path / "out")])
    assert info.value.code == 2


def test_cli_converts_a_detr_checkpoint_with_parity(tmp_path, torch_detr):
    torch.save({"model": torch_detr.state_dict()}, tmp_path / "detr.pth")
    argv = [str(tmp_path / "detr.pth"), str(tmp_path / "out"), "--num-classes", "3",
            "--num-queries", "5", "--num-heads", "4", "--rotation", "quaternion"]  # fmt: skip
    assert convert.main(argv) == 0
    variables, meta = convert.load_variables(tmp_path / "out")
    assert meta["model"] == "TransPose" and meta["layout"] == "detr"
    assert {k: meta["kwargs"][k] for k in DETR} == DETR
    assert meta["kwargs"]["rotation"] == "quaternion" and not meta["kwargs"]["pre_norm"]
    assert {name.split("/")[1] for name in meta["reinitialised"]} == {
        "rotation_embed", "translation_embed",
    }  # fmt: skip
    image = np.random.default_rng(4).normal(size=(2, 64, 96, 3)).astype(np.float32)
    out = jax.jit(TransPose(**meta["kwargs"]).apply)(variables, image)
    logits, boxes = torch_detr(image)
    assert rel_err(out["logits"], logits[-1]) < 1e-4
    assert rel_err(out["boxes"], boxes[-1]) < 1e-4
    assert rel_err(out["aux"]["logits"], logits[:-1]) < 1e-4
    assert rel_err(out["aux"]["boxes"], boxes[:-1]) < 1e-4


def test_mismatched_heads_are_reinitialised_and_listed(torch_detr):
    reference = zeros_reference(**{**DETR, "num_classes": 21, "num_queries": 21})
    variables, reinit = convert.convert_state_dict(
        detr_state(torch_detr), reference, prefixes={"backbone": convert.DETR_BACKBONE},
        reinit=convert.TRANSPOSE_HEADS, ignore=(r"num_batches_tracked$",),
    )  # fmt: skip
    heads = {name.split("/")[1] for name in reinit}
    assert heads == {"class_embed", "query_embed", "rotation_embed", "translation_embed"}
    assert variables["params"]["class_embed"]["kernel"].shape == (32, 22)
    np.testing.assert_array_equal(
        variables["params"]["bbox_embed"]["layers_2"]["kernel"],
        torch_detr.bbox_embed.layers[2].weight.detach().numpy().T,
    )


def _convert(state):
    return convert.convert_state_dict(
        state, zeros_reference(**DETR), prefixes={"backbone": convert.DETR_BACKBONE},
        reinit=convert.TRANSPOSE_HEADS, ignore=(r"num_batches_tracked$",),
    )  # fmt: skip


def test_missing_unexpected_and_misshaped_keys_are_named(torch_detr):
    state = detr_state(torch_detr)
    missing = dict(state)
    del missing["transformer.decoder.layers.0.linear1.bias"]
    with pytest.raises(convert.ConversionError, match=r"decoder\.layers\.0\.linear1\.bias"):
        _convert(missing)
    extra = {**state, "transformer.encoder.layers.0.extra.weight": np.zeros(3, np.float32)}
    with pytest.raises(convert.ConversionError, match=r"unexpected.*layers\.0\.extra\.weight"):
        _convert(extra)
    bad = dict(state)
    bad["backbone.0.body.layer2.0.conv1.weight"] = np.zeros((16, 4, 3, 3), np.float32)
    with pytest.raises(convert.ConversionError, match=r"layer2\.0\.conv1\.weight.*\(16, 4, 3, 3\)"):
        _convert(bad)


def test_unreadable_or_foreign_checkpoints_raise(tmp_path):
    with pytest.raises(convert.ConversionError, match="not found"):
        convert.load_torch_state_dict(tmp_path / "none.pth")
    torch.save({"model": {"w": torch.zeros(1)}, "args": argparse.Namespace(lr=1)}, tmp_path / "a")
    with pytest.raises(convert.ConversionError, match="weights_only"):
        convert.load_torch_state_dict(tmp_path / "a")
    with pytest.raises(convert.ConversionError, match="layout"):
        convert.detect_layout({"w": np.zeros(1)})
    state = {"conv1.weight": np.zeros((8, 3, 7, 7)), "layer1.0.conv1.weight": np.zeros(1)}
    with pytest.raises(convert.ConversionError, match="matches none of depths"):
        convert.infer_resnet(state)


def test_bin_script_documents_every_flag():
    script = pathlib.Path(__file__).resolve().parents[1] / "bin" / "convert-weights"
    done = subprocess.run([sys.executable, str(script), "--help"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    for action in convert.build_parser()._actions:
        for flag in action.option_strings:
            assert flag in done.stdout
        assert action.help, action.dest


def _cli_error(capsys, *argv) -> str:
    """Run ``convert.main``: exit 2 with one ``bin/convert-weights: error:`` line on stderr."""
    with pytest.raises(SystemExit) as info:
        convert.main([str(a) for a in argv])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("bin/convert-weights: error: "), err
    assert "Traceback" not in "".join(err), err
    return err[-1]


def test_cli_reports_bad_checkpoints_in_one_line(tmp_path, capsys):
    """Every input the CLI cannot convert is one argparse-style line naming the file, exit 2;
    NaN or inf weights are refused naming the keys, and nothing is written."""
    out = tmp_path / "out"
    assert "checkpoint not found: " + str(tmp_path / "none.pth") in _cli_error(
        capsys, tmp_path / "none.pth", out
    )
    (tmp_path / "bad.pth").write_text("garbage\n")
    assert f"{tmp_path / 'bad.pth'}: torch.load" in _cli_error(capsys, tmp_path / "bad.pth", out)
    state = make_torch_resnet(18, 8, seed=1).state_dict()
    short = {k: v for k, v in state.items() if k != "layer2.0.bn1.running_var"}
    torch.save(short, tmp_path / "short.pth")
    line = _cli_error(capsys, tmp_path / "short.pth", out)
    assert line.startswith(f"bin/convert-weights: error: {tmp_path / 'short.pth'}: ")
    assert "missing 1 key(s): 'layer2.0.bn1.running_var'" in line
    nan = dict(state)
    nan["layer1.0.conv1.weight"] = nan["layer1.0.conv1.weight"].clone()
    nan["layer1.0.conv1.weight"][0, 0, :2, 0] = float("nan")
    nan["bn1.running_var"] = torch.full_like(state["bn1.running_var"], float("inf"))
    nan["fc.weight"] = torch.full_like(state["fc.weight"], float("nan"))  # dropped: not named
    torch.save(nan, tmp_path / "nan.pth")
    line = _cli_error(capsys, tmp_path / "nan.pth", out)
    assert "NaN or inf values in 2 key(s)" in line, line
    assert "'layer1.0.conv1.weight' (2 of 576 values)" in line and "'bn1.running_var' (8" in line
    assert str(tmp_path / "nan.pth") in line and not out.exists()


def test_bin_script_exits_2_without_a_traceback(tmp_path):
    script = pathlib.Path(__file__).resolve().parents[1] / "bin" / "convert-weights"
    done = subprocess.run([sys.executable, str(script), str(tmp_path / "none.pth"),
                           str(tmp_path / "out")], capture_output=True, text=True)  # fmt: skip
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and "none.pth" in done.stderr.splitlines()[-1]


def test_load_variables_names_a_damaged_file(tmp_path):
    variables = {"params": {"conv1": {"kernel": np.ones((3, 3, 3, 8), np.float32)}}}
    convert.save_variables(tmp_path / "w", variables, {"model": "ResNet", "kwargs": {}})
    assert not [p.name for p in (tmp_path / "w").iterdir() if p.name.startswith(".")]
    blob = (tmp_path / "w" / convert.VARIABLES_FILE).read_bytes()
    (tmp_path / "w" / convert.VARIABLES_FILE).write_bytes(blob[: len(blob) // 2])
    with pytest.raises(
        convert.ConversionError, match=re.escape(f"{tmp_path / 'w'}/variables.msgpack: not a")
    ):
        convert.load_variables(tmp_path / "w")
    (tmp_path / "w" / convert.VARIABLES_FILE).write_bytes(blob)
    (tmp_path / "w" / convert.META_FILE).write_text('{"model": "ResNet", "kwa')
    with pytest.raises(
        convert.ConversionError, match=re.escape(f"{tmp_path / 'w'}/model.json: not valid JSON")
    ):
        convert.load_variables(tmp_path / "w")
    (tmp_path / "w" / convert.META_FILE).write_text("[1, 2]")
    with pytest.raises(convert.ConversionError, match=r"model\.json: expected an object"):
        convert.load_variables(tmp_path / "w")


def test_a_missing_checkpoint_is_named_before_torch_is_needed(tmp_path, monkeypatch):
    """Without torch installed, a mistyped path still reads "not found", not "install torch"."""
    from transpose_jax import convert

    monkeypatch.setitem(sys.modules, "torch", None)  # `import torch` raises ImportError
    with pytest.raises(convert.ConversionError, match=r"checkpoint not found: .*none\.pth"):
        convert.load_torch_state_dict(tmp_path / "none.pth")
    (tmp_path / "w.pth").write_bytes(b"x")
    with pytest.raises(convert.ConversionError, match=r"convert needs torch"):
        convert.load_torch_state_dict(tmp_path / "w.pth")


def test_half_precision_checkpoints_are_widened_to_float32(tmp_path):
    """A ``bfloat16`` (or ``float16``) state dict converts (numpy has no bfloat16: ``.numpy()``
    raised a TypeError traceback) and gives the features of the same weights in float32."""
    tmodel = make_torch_resnet(18, 8, seed=5)
    half = {k: v.to(torch.bfloat16) if v.is_floating_point() else v
            for k, v in tmodel.state_dict().items()}  # fmt: skip
    torch.save(half, tmp_path / "bf16.pth")
    state = convert.load_torch_state_dict(tmp_path / "bf16.pth")
    assert state["conv1.weight"].dtype == np.float32
    assert state["layer1.0.bn1.num_batches_tracked"].dtype == np.int64
    assert convert.main([str(tmp_path / "bf16.pth"), str(tmp_path / "out")]) == 0
    variables, meta = convert.load_variables(tmp_path / "out")
    tmodel.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in half.items()})
    image = np.random.default_rng(5).normal(size=(1, 64, 64, 3)).astype(np.float32)
    ours = jax.jit(ResNet(**meta["kwargs"]).apply)(variables, image)
    assert rel_err(ours["C5"], torch_features(tmodel, image)["C5"]) < 1e-4


def test_cli_refuses_bad_detr_flags_in_one_line(tmp_path, capsys, torch_detr):
    """Counts below 1, a head count that does not divide the checkpoint's d_model and a dropout
    outside [0, 1) are named by their flag (a ZeroDivisionError or ValueError traceback from the
    model's init before, or a silent 0-class conversion)."""
    torch.save({"model": torch_detr.state_dict()}, tmp_path / "detr.pth")
    out = tmp_path / "out"
    line = _cli_error(capsys, tmp_path / "detr.pth", out, "--num-heads", "5")
    assert "--num-heads 5: the checkpoint's d_model=32 (input_proj.weight) is not divisible" in line
    for flag, value in (("--num-heads", "0"), ("--num-classes", "0"), ("--num-queries", "-1"),
                        ("--num-classes", "two")):  # fmt: skip
        line = _cli_error(capsys, tmp_path / "detr.pth", out, flag, value)
        assert f"argument {flag}: must be an integer >= 1, got '{value}'" in line, line
    line = _cli_error(capsys, tmp_path / "detr.pth", out, "--dropout", "1.5")
    assert "argument --dropout: must be a number in [0, 1), got '1.5'" in line
    for value in ("-1", str(2**63)):  # 2**63 was an OverflowError traceback from the init key
        line = _cli_error(capsys, tmp_path / "detr.pth", out, "--seed", value)
        assert f"argument --seed: must be an integer in [0, 2**63), got '{value}'" in line, line
    assert not out.exists()
    with pytest.raises(convert.ConversionError, match=r"--num-queries 0: must be >= 1"):
        convert.convert_detr(detr_state(torch_detr), num_queries=0)


def test_a_head_present_in_part_is_refused_not_reinitialised(torch_detr):
    """A DETR box head with one tensor deleted (or mis-shaped) converted with exit 0: that
    tensor re-initialised beside the checkpoint's others, the log naming the head as fresh."""
    state = detr_state(torch_detr)
    for change in ({"bbox_embed.layers.2.weight": None},
                   {"bbox_embed.layers.0.weight": np.zeros((16, 32), np.float32)}):  # fmt: skip
        damaged = {k: v for k, v in {**state, **change}.items() if v is not None}
        with pytest.raises(convert.ConversionError, match=r"holds bbox_embed only in part: "
                           rf"'{next(iter(change))}' missing or mis-shaped"):  # fmt: skip
            _convert(damaged)
    whole = {k: v for k, v in state.items() if not k.startswith("class_embed.")}
    _, reinit = _convert(whole)  # a head missing whole is re-initialised, as before
    assert {n.split("/")[1] for n in reinit} >= {"class_embed"}


def test_damaged_or_misdirected_inputs_are_named(tmp_path, capsys):
    """A negative running variance (NaN features at every forward pass), a file that is not a
    checkpoint (told to re-save a DETR's 'model' entry), a folder ('not found') and DETR flags
    given for a ResNet (ignored) all converted or failed misleadingly."""
    out = tmp_path / "out"
    state = make_torch_resnet(18, 8, seed=1).state_dict()
    negative = {**state, "layer2.0.bn1.running_var": state["layer2.0.bn1.running_var"].clone()}
    negative["layer2.0.bn1.running_var"][0] = -1.0
    torch.save(negative, tmp_path / "neg.pth")
    line = _cli_error(capsys, tmp_path / "neg.pth", out)
    assert "'layer2.0.bn1.running_var': 1 negative batch-norm running variances" in line
    (tmp_path / "notes.txt").write_text("not a checkpoint\n")
    line = _cli_error(capsys, tmp_path / "notes.txt", out)
    assert "Not a torch checkpoint, or one cut short or damaged" in line and "DETR" not in line
    assert f"{tmp_path}: a folder; give the checkpoint file" in _cli_error(capsys, tmp_path, out)
    torch.save(state, tmp_path / "r18.pth")
    line = _cli_error(capsys, tmp_path / "r18.pth", out, "--num-classes", "7", "--seed", "3")
    assert "--num-classes, --seed: options of a DETR conversion; this is a torchvision" in line
    assert not out.exists()


def test_wrapped_and_prefixed_checkpoints_convert(tmp_path, capsys):
    """A DistributedDataParallel model's 'module.' keys and a state dict under 'state_dict' or
    'ema' (Lightning, timm, mmcv) failed as an unknown layout or a non-tensor entry; they convert
    to the same weights as the plain file. A Hugging Face DETR is named as such."""
    state = make_torch_resnet(18, 8, seed=2).state_dict()
    torch.save(state, tmp_path / "plain.pth")
    assert convert.main([str(tmp_path / "plain.pth"), str(tmp_path / "plain")]) == 0
    reference, _ = convert.load_variables(tmp_path / "plain")
    prefixed = {f"module.{k}": v for k, v in state.items()}
    for name, saved in [
        ("ddp", prefixed),
        ("lightning", {"state_dict": state, "epoch": 3}),
        ("ema", {"ema": prefixed, "optimizer": {"lr": 0.1}}),
    ]:
        torch.save(saved, tmp_path / f"{name}.pth")
        assert convert.main([str(tmp_path / f"{name}.pth"), str(tmp_path / name)]) == 0
        variables, _ = convert.load_variables(tmp_path / name)
        jax.tree.map(np.testing.assert_array_equal, variables, reference)
    hf = {"model.backbone.conv_encoder.model.conv1.weight": torch.zeros(8, 3, 7, 7),
          "class_labels_classifier.weight": torch.zeros(92, 256)}  # fmt: skip
    torch.save(hf, tmp_path / "hf.bin")
    line = _cli_error(capsys, tmp_path / "hf.bin", tmp_path / "hf")
    assert "a Hugging Face transformers DetrForObjectDetection checkpoint" in line


def test_an_output_that_is_a_file_is_refused_before_converting(tmp_path, capsys):
    """An existing file as the output folder failed with '[Errno 17] File exists' after the
    whole conversion; a DC5 checkpoint converted without --dilation is warned about."""
    state = make_torch_resnet(18, 8, seed=2).state_dict()
    torch.save(state, tmp_path / "detr-r50-dc5.pth")
    (tmp_path / "notes.txt").write_text("")
    for out in (tmp_path / "notes.txt", tmp_path / "notes.txt" / "sub"):
        line = _cli_error(capsys, tmp_path / "detr-r50-dc5.pth", out)
        assert f"{out}: {tmp_path / 'notes.txt'} is a file; the output is a folder" in line
    assert convert.main([str(tmp_path / "detr-r50-dc5.pth"), str(tmp_path / "out")]) == 0
    err = capsys.readouterr().err  # bin/convert-weights' own log handler
    assert "the name says DC5" in err and "--dilation is not given" in err
