"""Streaming inference: frame-by-frame predictions equal the batch evaluator's, in both history modes."""

from __future__ import annotations

import numpy as np
import pytest

from ltfed.deploy.streaming import StreamingPredictor, stream_recording
from ltfed.models import MODELS
from ltfed.train.evaluate import predict

MODEL_NAMES = sorted(MODELS)
TOLERANCE = dict(rtol=1e-5, atol=1e-6)


def _stream(stream: StreamingPredictor, recording, *, ground_truth: bool) -> np.ndarray:
    """Drive every episode of `recording` in turn (reset between drives), one prediction per frame."""
    return stream_recording(stream, recording, history_mode="ground_truth" if ground_truth else "closed_loop")


@pytest.mark.parametrize("name", MODEL_NAMES)
@pytest.mark.parametrize("history_mode", ["ground_truth", "closed_loop"])
def test_streaming_equals_evaluation_in_both_history_modes(model_factory, tiny_recording, name, history_mode):
    """Feeding the measured previous angle reproduces `predict(history_mode="ground_truth")`; feeding
    None (the model drives on its own predictions) reproduces closed-loop evaluation."""
    model = model_factory(name)
    expected = predict(model, tiny_recording, history_mode=history_mode)

    streamed = _stream(StreamingPredictor(model), tiny_recording, ground_truth=history_mode == "ground_truth")

    np.testing.assert_allclose(streamed, expected, **TOLERANCE)


def test_streaming_history_modes_differ_for_a_model_reading_steering(model_factory, tiny_recording):
    """Sanity check of the two tests above: the history source matters for LTTD."""
    model = model_factory("lttd")

    measured = _stream(StreamingPredictor(model), tiny_recording, ground_truth=True)
    own = _stream(StreamingPredictor(model), tiny_recording, ground_truth=False)

    assert not np.allclose(measured, own, atol=1e-4)


@pytest.mark.parametrize("name", MODEL_NAMES)
def test_reset_starts_a_fresh_drive(model_factory, tiny_recording, name):
    """After a drive and `reset()`, the next drive's predictions equal a fresh predictor's."""
    model = model_factory(name)
    used = StreamingPredictor(model)
    for t in range(12):  # drive a while on other frames (episode of id 0: frames 7..18)
        used.step(tiny_recording.frames[7 + t], previous_steering_rad=float(tiny_recording.steering_rad[6 + t]))
    a, b = tiny_recording.episode_bounds()[0]

    used.reset()
    after_reset = [used.step(tiny_recording.frames[t]) for t in range(a, b)]
    fresh = StreamingPredictor(model)
    from_fresh = [fresh.step(tiny_recording.frames[t]) for t in range(a, b)]

    np.testing.assert_allclose(after_reset, from_fresh, rtol=0, atol=1e-7)


def test_previous_steering_at_the_first_frame_of_a_drive_is_ignored(model_factory, tiny_recording):
    """There is no previous frame at a drive's start, so a stray measured angle cannot leak in."""
    model = model_factory("lttd")
    frame = tiny_recording.frames[0]

    with_value = StreamingPredictor(model).step(frame, previous_steering_rad=0.4)
    without = StreamingPredictor(model).step(frame)

    assert with_value == pytest.approx(without, abs=1e-7)


def test_streaming_puts_the_model_in_eval_mode(model_factory):
    model = model_factory("lttd").train()

    StreamingPredictor(model)

    assert not model.training


def test_bf16_streaming_stays_close_to_fp32_and_an_unknown_precision_is_refused(model_factory, tiny_recording):
    from ltfed.errors import ConfigError

    model = model_factory("lttd")
    fp32 = _stream(StreamingPredictor(model), tiny_recording, ground_truth=True)
    bf16 = _stream(StreamingPredictor(model, precision="bf16"), tiny_recording, ground_truth=True)

    assert bf16.dtype == np.float32 and not np.array_equal(bf16, fp32)  # it ran in bfloat16 ...
    np.testing.assert_allclose(bf16, fp32, rtol=0, atol=0.02)  # ... 8 bits of mantissa, not a different model
    with pytest.raises(ConfigError, match="--precision"):
        StreamingPredictor(model, precision="fp16")


def test_a_compiled_streaming_step_predicts_as_the_eager_one(model_factory, tiny_recording,
                                                             compile_without_codegen):
    """StreamingPredictor(compiled=True): the step through torch.compile (`ltfed.devices.compiled`, which falls
    back to the eager step where no compiler works), the same angles to rounding in both history modes."""
    from torch._dynamo.eval_frame import OptimizedModule

    model = model_factory("lttd")
    fast = StreamingPredictor(model, compiled=True)
    assert isinstance(fast._step, OptimizedModule)  # compiled here: this machine has a C++ compiler
    for mode in ("ground_truth", "closed_loop"):
        eager = stream_recording(StreamingPredictor(model), tiny_recording, history_mode=mode)
        np.testing.assert_allclose(stream_recording(fast, tiny_recording, history_mode=mode), eager, atol=1e-6)
