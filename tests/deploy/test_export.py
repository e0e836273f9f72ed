"""ONNX export and the onnxruntime predictor: the exported step is the PyTorch streaming step, in both
history modes, from a drive's first frame; the graph carries what a vehicle needs; bad input is refused."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

from ltfed.cli import main  # noqa: E402
from ltfed.deploy.export import ExportError, export_onnx, export_run  # noqa: E402
from ltfed.deploy.runtime import OnnxStreamingPredictor  # noqa: E402
from ltfed.deploy.streaming import StreamingPredictor, stream_recording  # noqa: E402
from ltfed.errors import CheckpointError, ConfigError  # noqa: E402
from ltfed.models import MODELS  # noqa: E402
from tiny import run_cli, train_tiny_run  # noqa: E402

PARITY_RAD = 1e-5  # the bar: the exported step equals the PyTorch one within 1e-5 rad


def _exported(model, config, tmp_path, name="model"):
    return OnnxStreamingPredictor(export_onnx(model, config, tmp_path / f"{name}.onnx"))


@pytest.mark.parametrize("name", sorted(MODELS))
def test_every_model_exports_and_its_graph_streams_like_pytorch_in_both_history_modes(
        name, tiny_model_config, model_factory, tiny_recording, tmp_path):
    model = model_factory(name)
    exported = _exported(model, replace(tiny_model_config, name=name), tmp_path, name)

    for mode in ("ground_truth", "closed_loop"):  # every episode from its first frame (an empty history)
        expected = stream_recording(StreamingPredictor(model), tiny_recording, history_mode=mode)
        np.testing.assert_allclose(stream_recording(exported, tiny_recording, history_mode=mode), expected,
                                   rtol=0, atol=PARITY_RAD, err_msg=f"{name}, {mode}")


def test_lttd_reading_provenance_exports_with_its_own_history_bits(tiny_model_config, tiny_recording, tmp_path):
    from conftest import make_model

    config = replace(tiny_model_config, fusion=replace(tiny_model_config.fusion, history_provenance=True))
    model = make_model(config)
    exported = _exported(model, config, tmp_path)

    measured = stream_recording(exported, tiny_recording, history_mode="ground_truth")
    own = stream_recording(exported, tiny_recording, history_mode="closed_loop")

    np.testing.assert_allclose(own, stream_recording(StreamingPredictor(model), tiny_recording,
                                                     history_mode="closed_loop"), rtol=0, atol=PARITY_RAD)
    np.testing.assert_allclose(measured, stream_recording(StreamingPredictor(model), tiny_recording),
                               rtol=0, atol=PARITY_RAD)
    assert not np.allclose(measured, own, atol=1e-4)  # the history's source reaches the graph


def test_the_graph_carries_what_a_vehicle_needs(tiny_model_config, model_factory, tmp_path):
    import onnx

    from ltfed import __version__

    model = model_factory("lttd")
    path = export_onnx(model, tiny_model_config, tmp_path / "lttd.onnx")
    meta = json.loads({p.key: p.value for p in onnx.load(str(path)).metadata_props}["ltfed"])

    assert meta["ltfed_version"] == __version__ and meta["model_name"] == "lttd"
    assert (meta["image_height"], meta["image_width"]) == (tiny_model_config.backbone.image_height,
                                                           tiny_model_config.backbone.image_width)
    assert meta["history_len"] == tiny_model_config.history_len
    assert meta["steering_mean"] == pytest.approx(0.03) and meta["steering_std"] == pytest.approx(0.2)
    assert meta["state"]["pooled"]["shape"] == [tiny_model_config.history_len, model.backbone.out_dim]
    assert meta["model"]["fusion"]["hidden_dim"] == tiny_model_config.fusion.hidden_dim
    assert not list(tmp_path.glob(".*.tmp"))  # written through a temporary file, then renamed


def test_the_runtime_needs_neither_torch_nor_the_rest_of_ltfed(tiny_model_config, model_factory, tmp_path):
    path = export_onnx(model_factory("lttd"), tiny_model_config, tmp_path / "lttd.onnx")
    script = ("import sys, numpy as np\n"
              "from ltfed.deploy.runtime import OnnxStreamingPredictor\n"
              f"p = OnnxStreamingPredictor({str(path)!r})\n"
              "angle = p.step(np.zeros(p.frame_shape, np.uint8))\n"
              "assert np.isfinite(angle)\n"
              "loaded = sorted(m for m in sys.modules if m == 'torch' or m.startswith('ltfed.'))\n"
              "print(loaded)\n")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)

    assert result.stdout.strip() == "['ltfed.deploy', 'ltfed.deploy.runtime']"


def test_the_runtime_refuses_a_frame_of_the_wrong_size_or_type(tiny_model_config, model_factory, tmp_path):
    exported = _exported(model_factory("lttd"), tiny_model_config, tmp_path)
    height, width, _ = exported.frame_shape

    with pytest.raises(ValueError, match=r"expected uint8 \(16, 32, 3\)"):
        exported.step(np.zeros((height + 1, width, 3), np.uint8))
    with pytest.raises(ValueError, match="float32"):
        exported.step(np.zeros((height, width, 3), np.float32))


def test_the_runtime_refuses_a_missing_a_corrupt_and_a_foreign_file(tmp_path):
    import onnx
    from onnx import TensorProto, helper

    from ltfed.errors import CheckpointError  # an LtfedError: the CLI says it in one line

    with pytest.raises(CheckpointError, match="ltfed export"):
        OnnxStreamingPredictor(tmp_path / "missing.onnx")
    for name, content in (("corrupt.onnx", b"not a graph"), ("empty.onnx", b"")):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(CheckpointError, match=name):
            OnnxStreamingPredictor(tmp_path / name)
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])
    foreign = tmp_path / "foreign.onnx"
    # an opset onnxruntime loads: onnx's default follows its own release (onnx 1.24 stamps 29, which
    # onnxruntime 1.32 refuses), and the file must load for the missing metadata to be what is refused
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(foreign))
    with pytest.raises(CheckpointError, match="no 'ltfed' metadata"):
        OnnxStreamingPredictor(foreign)


def test_export_refuses_a_file_name_that_is_not_onnx(tiny_model_config, model_factory, tmp_path):
    with pytest.raises(ConfigError, match=r"\.onnx"):
        export_onnx(model_factory("lttd"), tiny_model_config, tmp_path / "lttd.bin")
    assert issubclass(ExportError, Exception)


# ------------------------------------------------------------------------------ the command line, end to end


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A tiny trained run of lttd, gru, steering_ar (a few seconds)."""
    return train_tiny_run(tmp_path_factory.mktemp("run"), "lttd,gru,steering_ar")


_cli = run_cli


def _scores(stdout: str) -> dict[str, float]:
    return {line.split(":")[0]: float(line.split("RMSE ")[1].split()[0]) for line in stdout.splitlines()}


@pytest.mark.slow
@pytest.mark.parametrize("history", ["ground-truth", "closed-loop"])
def test_export_then_eval_on_onnxruntime_reproduces_the_pytorch_test_rmse(run_dir, history):
    code, stdout = _cli("export", str(run_dir))
    assert code == 0 and stdout.count("wrote ") == 3
    assert sorted(p.name for p in (run_dir / "export").iterdir()) == ["gru.onnx", "lttd.onnx", "steering_ar.onnx"]

    _, torch_out = _cli("eval", str(run_dir), "--history", history, "--no-progress")
    _, onnx_out = _cli("eval", str(run_dir), "--history", history, "--backend", "onnxruntime", "--no-progress")

    torch_scores, onnx_scores = _scores(torch_out), _scores(onnx_out)
    assert set(onnx_scores) == {"lttd", "gru", "steering_ar"} and "onnxruntime" in onnx_out
    for name, rmse in torch_scores.items():
        assert onnx_scores[name] == pytest.approx(rmse, abs=1e-5), name


@pytest.mark.slow
def test_export_of_one_model_to_a_named_file(run_dir, tmp_path):
    code, stdout = _cli("export", str(run_dir), "--model", "gru", "--out", str(tmp_path / "car.onnx"))

    assert code == 0 and (tmp_path / "car.onnx").is_file()
    assert OnnxStreamingPredictor(tmp_path / "car.onnx").metadata["checkpoint"] == "gru"


@pytest.mark.slow
def test_export_and_eval_refuse_unknown_models_missing_graphs_and_one_file_for_many(run_dir, tmp_path, capsys):
    with pytest.raises(ConfigError, match="no model 'nope'"):
        export_run(run_dir, models=["nope"])
    with pytest.raises(ConfigError, match="a file holds one model"):
        export_run(run_dir, out=tmp_path / "all.onnx")
    with pytest.raises(CheckpointError, match="not a run directory"):
        export_run(tmp_path)
    copy = tmp_path / "copy"
    copy.mkdir()
    for f in run_dir.glob("*.*"):
        if f.is_file():
            (copy / f.name).write_bytes(f.read_bytes())

    code = main(["eval", str(copy), "--backend", "onnxruntime", "--no-progress"])

    assert code == 2 and "ltfed export" in capsys.readouterr().err


@pytest.mark.slow
def test_int8_export_quantises_the_image_path_only_and_is_scored_like_fp32(run_dir, capsys):
    import onnx

    code, stdout = _cli("export", str(run_dir), "--int8", "--no-progress")
    assert code == 0 and stdout.count(".int8.onnx") == 3

    graphs = {name: onnx.load(str(run_dir / "export" / f"{name}.int8.onnx")) for name in ("lttd", "steering_ar")}
    quantised = {name: sum(n.op_type == "QuantizeLinear" for n in g.graph.node) for name, g in graphs.items()}
    assert quantised["lttd"] > 0 and quantised["steering_ar"] == 0  # the AR reads no image: nothing to quantise
    meta = OnnxStreamingPredictor(run_dir / "export" / "lttd.int8.onnx").metadata
    assert meta["precision"] == "int8" and meta["calibration_steps"] > 0

    _, fp32 = _cli("eval", str(run_dir), "--backend", "onnxruntime", "--no-progress")
    _, int8 = _cli("eval", str(run_dir), "--backend", "onnxruntime", "--precision", "int8", "--no-progress")
    fp32_scores, int8_scores = _scores(fp32), _scores(int8)
    assert "onnxruntime int8" in int8
    assert int8_scores["steering_ar"] == pytest.approx(fp32_scores["steering_ar"], abs=1e-7)
    assert int8_scores["lttd"] == pytest.approx(fp32_scores["lttd"], rel=0.5)  # close
    # and not the fp32 graph again: its angles differ (the printed RMSE, 5 digits, may not show it)
    export = run_dir / "export"
    if not (export / "lttd.onnx").is_file():
        assert _cli("export", str(run_dir), "--no-progress")[0] == 0
    graphs = [OnnxStreamingPredictor(export / name) for name in ("lttd.onnx", "lttd.int8.onnx")]
    frames = np.random.default_rng(0).integers(0, 256, size=(8, *graphs[0].frame_shape), dtype=np.uint8)
    angles = np.array([[graph.step(frame, 0.01) for graph in graphs] for frame in frames])
    assert np.abs(angles[:, 0] - angles[:, 1]).max() > 0


def test_each_backend_refuses_a_precision_it_does_not_run(tmp_path):
    from ltfed.run.pipeline import evaluate_run

    with pytest.raises(ConfigError, match="the torch backend runs"):
        evaluate_run(tmp_path, precision="int8")
    with pytest.raises(ConfigError, match="the onnxruntime backend runs"):
        evaluate_run(tmp_path, backend="onnxruntime", precision="bf16")
