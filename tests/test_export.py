"""ONNX export: onnx.checker, onnxruntime and OpenCV against torch, and the model directory."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")

import cv2  # noqa: E402
import onnxruntime as ort  # noqa: E402

from fgam.errors import InvalidModel  # noqa: E402
from fgam.modeldir import load_model_dir  # noqa: E402
from fgam.train.checkpoint import load_checkpoint, save_checkpoint  # noqa: E402
from fgam.train.export import check_onnx, export_checkpoint, onnx_bytes  # noqa: E402
from fgam.train.model import ArchConfig, build_model  # noqa: E402


def _trained_looking(arch="fgam", width=0.25, size=(64, 80), seed=0):
    """A model with non-trivial batch-norm statistics (as after training)."""
    torch.manual_seed(seed)
    model = build_model(ArchConfig(arch, width, size))
    model.train()
    with torch.no_grad():
        for _ in range(3):
            model(torch.rand(4, 1, *size))
    return model.eval()


@pytest.mark.parametrize(("arch", "size"), [("fgam", (64, 80)), ("yolov3-tiny", (64, 96))])
def test_onnx_passes_checker_and_matches_torch_in_ort_and_cv2(tmp_path, arch, size):
    model = _trained_looking(arch, 0.25, size)
    data = onnx_bytes(model)
    proto = onnx.load_from_string(data)
    onnx.checker.check_model(proto, full_check=True)
    assert proto.opset_import[0].version == 17
    dims = [d.dim_value for d in proto.graph.input[0].type.tensor_type.shape.dim]
    assert dims == [1, 1, *size]
    resize = [n for n in proto.graph.node if n.op_type == "Resize"]
    assert len(resize) == 1
    assert any(a.name == "mode" and a.s == b"nearest" for a in resize[0].attribute)
    consts = {i.name for i in proto.graph.initializer} | {
        o for n in proto.graph.node if n.op_type == "Constant" for o in n.output
    }
    assert resize[0].input[2] in consts  # the scales are a constant

    x = np.random.default_rng(1).random((1, 1, *size), dtype=np.float32)
    with torch.no_grad():
        ref = [t.numpy() for t in model(torch.from_numpy(x))]
    got = ort.InferenceSession(data, providers=["CPUExecutionProvider"]).run(None, {"image": x})
    for r, g in zip(ref, got, strict=True):
        np.testing.assert_allclose(g, r, atol=1e-4, rtol=0)

    path = tmp_path / "m.onnx"
    path.write_bytes(data)
    net = cv2.dnn.readNetFromONNX(str(path))
    net.setInput(x)
    outs = net.forward([f"head_{s}" for s in model.strides])
    for r, g in zip(ref, outs, strict=True):
        np.testing.assert_allclose(np.asarray(g).reshape(r.shape), r, atol=1e-3, rtol=0)

    check = check_onnx(model, data)
    assert check.ort_max_abs <= 1e-4 and check.cv2_max_abs <= 1e-3


def test_check_onnx_catches_a_different_model():
    a, b = _trained_looking(seed=0), _trained_looking(seed=1)
    with pytest.raises(InvalidModel, match="differs from torch"):
        check_onnx(a, onnx_bytes(b), check_cv2=False)
    with pytest.raises(InvalidModel, match="onnx.checker"):
        check_onnx(a, b"not an onnx file", check_cv2=False)


def _checkpoint(tmp_path, model):
    templates = [
        np.tile(np.arange(30, dtype=np.uint8), (40, 1)),
        np.arange(1200, dtype=np.uint8).reshape(40, 30),
    ]
    state = {
        "arch": model.config.to_dict(),
        "model": model.state_dict(),
        "meta": {
            "anchors": [[(10.0, 12.0)] * 3, [(5.0, 6.0)] * 3],
            "image_size": (256, 320),
            "templates": templates,
            "safeguards": {"ncc_floor": 0.42},
            "training": {"n_images": 3},
            "scores": {"val_detection": {"recall": 1.0}},
        },
    }
    return save_checkpoint(tmp_path / "best.pt", state), templates


def test_export_checkpoint_writes_a_loadable_model_dir(tmp_path):
    model = _trained_looking()
    ckpt, templates = _checkpoint(tmp_path, model)
    out = export_checkpoint(ckpt, tmp_path / "model")
    m = load_model_dir(out)
    config, onnx_path, loaded = m.config, m.onnx_path, m.templates
    assert config.arch == "fgam" and config.input_size == (64, 80)
    assert config.strides == (8, 4)
    assert config.anchors[0][0] == (10.0, 12.0)
    assert config.image_size == (256, 320)
    assert (config.confidence, config.nms_iou, config.k) == (0.85, 0.5, 2)
    assert config.safeguards.ncc_floor == 0.42
    assert config.training["n_images"] == 3
    assert config.scores["val_detection"]["recall"] == 1.0
    assert config.scores["onnx_vs_torch_max_abs"] <= 1e-4
    for t, u in zip(templates, loaded, strict=True):
        np.testing.assert_array_equal(t, u)
    x = np.random.default_rng(2).random((1, 1, 64, 80), dtype=np.float32)
    got = ort.InferenceSession(str(onnx_path)).run(None, {"image": x})
    with torch.no_grad():
        ref = model(torch.from_numpy(x))
    np.testing.assert_allclose(got[1], ref[1].numpy(), atol=1e-4, rtol=0)
    # the checkpoint alone rebuilds the same directory
    again = export_checkpoint(load_checkpoint(ckpt), tmp_path / "again")
    assert (again / "model.onnx").read_bytes() == (out / "model.onnx").read_bytes()


def test_export_rejects_a_bad_checkpoint(tmp_path):
    with pytest.raises(InvalidModel, match="does not exist"):
        export_checkpoint(tmp_path / "none.pt", tmp_path / "m")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(InvalidModel, match="unreadable"):
        export_checkpoint(tmp_path / "junk.pt", tmp_path / "m")
    model = _trained_looking()
    ckpt, _ = _checkpoint(tmp_path, model)
    state = load_checkpoint(ckpt)
    state["arch"]["width"] = 0.5
    with pytest.raises(InvalidModel, match="does not match its architecture"):
        export_checkpoint(state, tmp_path / "m")


SCRIPT = Path(__file__).resolve().parents[1] / "export" / "export_onnx.py"


def _run_script(*args: str, torch_missing: bool = False) -> subprocess.CompletedProcess:
    """``python export/export_onnx.py ARGS``, where `torch_missing`: in an interpreter
    where ``import torch`` fails as it does without the train extra."""
    # A None entry in sys.modules makes `import torch` raise ModuleNotFoundError('torch').
    guard = "sys.modules['torch'] = None; " if torch_missing else ""
    code = (
        f"import runpy, sys; {guard}sys.argv = [{str(SCRIPT)!r}, *sys.argv[1:]]; "
        "runpy.run_path(sys.argv[0], run_name='__main__')"
    )
    cmd = [sys.executable, "-c", code, *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300)


def test_export_script_without_torch_says_so_in_one_line(tmp_path):
    done = _run_script(
        "--checkpoint", str(tmp_path / "best.pt"), "--out", str(tmp_path / "m"), torch_missing=True
    )
    assert (done.returncode, done.stdout) == (2, ""), done.stderr
    assert done.stderr == (
        "fgam export: error: needs torch; install the training extra with "
        "`pip install 'fgam[train]'`\n"
    )


def test_export_script_reports_a_missing_checkpoint_in_one_line(tmp_path):
    missing = tmp_path / "nope.pt"
    done = _run_script("--checkpoint", str(missing), "--out", str(tmp_path / "m"))
    assert (done.returncode, done.stdout) == (2, ""), done.stderr
    assert done.stderr == f"fgam export: error: checkpoint {str(missing)!r} does not exist\n"
    assert not (tmp_path / "m").exists()
