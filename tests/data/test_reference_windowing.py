"""`data.windowing = "reference"`: the paper's 100-frame chunks, every 5th frame for training, every frame for
testing."""

from __future__ import annotations

import contextlib
import copy
import io
import json
from dataclasses import replace

import numpy as np
import pytest
import realdata as rd
import torch
from tiny import TINY_MODEL

from ltfed.cli import main
from ltfed.config import load_config
from ltfed.data.recording import DrivingRecording
from ltfed.data.reference import ReferenceWindowing, apply_windowing, chunk_recording, file_lists
from ltfed.data.windows import TARGET_MASK, load_runs, run_indices, tile_runs
from ltfed.errors import ConfigError
from ltfed.federated.partition import GIVEN, partition_episodes, resolve_scheme
from ltfed.federated.config import FederationConfig
from ltfed.federated.silo import BatchStream
from ltfed.federated.simulator import run_federation
from ltfed.models import build
from ltfed.data.splits import DataConfig, split_episodes
from ltfed.run.config import RunConfig
from ltfed.train.evaluate import evaluate
from ltfed.train.loop import TrainConfig, epoch_runs, masked_mse, sample_batches

HISTORY = 3
REFERENCE = ReferenceWindowing()  # the paper's: 100-frame chunks, every 5th frame
SCALE = 1e-3  # steering of frame i is i * SCALE: a batch's targets name their frames
TRAIN = TrainConfig(runs_per_batch=4, targets_per_run=16, augment_flip=False, augment_shift_px=0)


def labelled_recording(episodes: list[tuple[int, dict]], *, height: int = 4, width: int = 4) -> DrivingRecording:
    """Episodes (length, conditions) in storage order; steering of frame i is i * SCALE."""
    n = sum(length for length, _ in episodes)
    frames = np.random.default_rng(0).integers(0, 256, size=(n, height, width, 3), dtype=np.uint8)
    episode = np.concatenate([np.full(length, k, dtype=np.int64) for k, (length, _) in enumerate(episodes)])
    return DrivingRecording(frames=frames, steering_rad=(np.arange(n) * SCALE).astype(np.float32), episode=episode,
                            conditions=[dict(info) for _, info in episodes], name="labelled")


def one_file(lengths: list[int], source: str = "train/0.npz", **labels) -> list[tuple[int, dict]]:
    return [(length, {"source": source, "condition": f"seq{k}", **labels}) for k, length in enumerate(lengths)]


def chunk_starts(recording: DrivingRecording) -> np.ndarray:
    return np.array([a for a, _ in recording.episode_bounds()])


def served_targets(recording: DrivingRecording, batches) -> np.ndarray:
    """How often each frame is a counted target over `batches` (targets decoded from the steering)."""
    frames = np.concatenate([np.rint(b.targets[b.target_valid].numpy() / SCALE).astype(np.int64) for b in batches])
    return np.bincount(frames, minlength=recording.n_frames)


# ------------------------------------------------------------------------------------------ chunks


def test_chunks_are_100_frames_in_storage_order_the_last_one_shorter():
    """One file list of three true sequences (130 + 95 + 40 frames) -> chunks of 100, 100, 65 frames."""
    recording = labelled_recording(one_file([130, 95, 40]))

    chunked = chunk_recording(recording, REFERENCE, training=True)

    assert [b - a for a, b in chunked.episode_bounds()] == [100, 100, 65]
    assert chunked.episode_ids().tolist() == [0, 1, 2]
    assert chunked.frames is recording.frames  # storage order kept, nothing copied or reordered
    np.testing.assert_array_equal(chunked.steering_rad, recording.steering_rad)


def test_each_file_list_is_cut_on_its_own():
    """Chunks never join two sources (silo files); an episode without a source is a list of its own."""
    recording = labelled_recording(one_file([130], "train/0.npz", silo=0) + one_file([150], "train/1.npz", silo=1)
                                   + [(30, {}), (20, {})])

    assert file_lists(recording) == [(0, 130), (130, 280), (280, 310), (310, 330)]
    chunked = chunk_recording(recording, REFERENCE, training=False)
    assert [b - a for a, b in chunked.episode_bounds()] == [100, 30, 100, 50, 30, 20]


def test_chunks_keep_their_parent_episodes_labels_in_their_own_dicts():
    recording = labelled_recording(one_file([130, 95], silo=2, split="train"))

    chunked = chunk_recording(recording, REFERENCE, training=True)

    # chunk 1 starts at frame 100, inside the first sequence
    assert [c["condition"] for c in chunked.conditions] == ["seq0", "seq0", "seq1"]
    assert [c["parent_episode"] for c in chunked.conditions] == [0, 0, 1]
    assert all(c["silo"] == 2 and c["split"] == "train" for c in chunked.conditions)
    chunked.conditions[0]["condition"] = "changed"
    assert recording.conditions[0]["condition"] == "seq0" and chunked.conditions[1]["condition"] == "seq0"


def test_the_first_frame_of_every_chunk_has_no_history_even_inside_a_true_sequence():
    recording = labelled_recording(one_file([130, 95]))
    chunked = chunk_recording(recording, REFERENCE, training=False)
    runs = tile_runs(chunked, targets_per_run=1)  # one run per frame

    _, valid = run_indices(runs, history_len=HISTORY, targets_per_run=1)

    history = valid[:, :HISTORY]
    starts = chunk_starts(chunked)
    assert starts.tolist() == [0, 100, 200]  # 100 is inside the first true sequence, 200 inside the second
    assert not history[starts].any()
    assert history[101].tolist() == [False, False, True]  # then the history fills from the chunk's start
    assert history[103].all()
    # the reference ignores the true boundary at 130 inside chunk 1: frame 130's history is frames 127..129
    assert history[130].all()


def test_windows_never_cross_chunk_boundaries():
    recording = labelled_recording(one_file([130, 95, 40]))
    chunked = chunk_recording(recording, REFERENCE, training=True)
    for seed in range(3):
        runs = epoch_runs(chunked, TRAIN, np.random.default_rng(seed))
        index, valid = run_indices(runs, history_len=HISTORY, targets_per_run=TRAIN.targets_per_run)
        run_chunk = chunked.episode[runs[:, 1]]
        assert np.all(chunked.episode[index[valid]] == np.broadcast_to(run_chunk[:, None], index.shape)[valid])


# ----------------------------------------------------------------------------------- training targets


def test_training_targets_are_exactly_every_fifth_frame_of_each_chunk():
    recording = labelled_recording(one_file([130, 95, 40]))

    chunked = chunk_recording(recording, REFERENCE, training=True)

    mask = chunked.extras[TARGET_MASK]
    expected = np.concatenate([np.arange(0, 100, 5), 100 + np.arange(0, 100, 5), 200 + np.arange(0, 65, 5)])
    assert np.flatnonzero(mask).tolist() == expected.tolist()
    assert int(mask.sum()) == 20 + 20 + 13


@pytest.mark.parametrize("targets_per_run", [16, 3])  # 3 < stride: runs without a selected target are dropped
def test_one_epoch_serves_every_selected_target_exactly_once(targets_per_run):
    recording = labelled_recording(one_file([130, 95, 40]))
    chunked = chunk_recording(recording, REFERENCE, training=True)
    config = replace(TRAIN, targets_per_run=targets_per_run)
    rng = np.random.default_rng(0)

    runs = epoch_runs(chunked, config, rng)
    batches = list(sample_batches(chunked, runs, config, HISTORY, rng, with_images=True))

    np.testing.assert_array_equal(served_targets(chunked, batches), chunked.extras[TARGET_MASK].astype(np.int64))
    assert all(b.target_valid.any(dim=1).all() for b in batches)  # no run is spent without a target
    # the run layout is kept: unselected positions still supply real history frames
    assert sum(int(b.valid.sum()) for b in batches) > 4 * sum(int(b.target_valid.sum()) for b in batches)


def test_the_loss_ignores_positions_outside_the_target_mask(model_factory):
    """Changing the steering of an unselected target frame leaves the masked loss of a
    single-frame model (no steering input) unchanged; without the mask it changes."""
    recording = chunk_recording(labelled_recording(one_file([40]), height=16, width=32), REFERENCE, training=True)
    model = model_factory("single_frame")
    runs = tile_runs(recording, targets_per_run=16)
    mask = recording.extras[TARGET_MASK]

    def loss(target_mask) -> float:
        batch = load_runs(recording, runs, history_len=model.history_len, targets_per_run=16, target_mask=target_mask)
        return float(masked_mse(model, batch))

    with torch.no_grad():
        before, before_all = loss(mask), loss(None)
        recording.steering_rad[7] += 1.0  # frame 7: position 7 of chunk 0, not a target
        assert loss(mask) == pytest.approx(before, rel=1e-6)
        assert loss(None) != pytest.approx(before_all, rel=1e-3)


def test_the_federated_batch_stream_honours_the_mask_from_frames_and_from_cached_features():
    recording = chunk_recording(labelled_recording(one_file([130, 95, 40])), REFERENCE, training=True)
    features = np.random.default_rng(0).random((recording.n_frames, 2, 4)).astype(np.float32)
    per_epoch = len(epoch_runs(recording, TRAIN, np.random.default_rng(0)))
    for cached in (None, features):
        stream = BatchStream(recording, TRAIN, HISTORY, np.random.default_rng(1), with_images=True, features=cached)
        batches = [next(stream) for _ in range(per_epoch * 2 // TRAIN.runs_per_batch)]  # about two epochs
        assert (batches[0].tokens is not None) == (cached is not None)
        served = served_targets(recording, batches)
        assert np.all(served[~recording.extras[TARGET_MASK]] == 0)
        assert served[recording.extras[TARGET_MASK]].min() >= 1


def test_the_batched_engine_honours_the_mask_as_the_loop_engine_does(tiny_model_config):
    from ltfed.data.features import encode_recording

    silos = [chunk_recording(labelled_recording(one_file([45, 35], f"train/{s}.npz"), height=16, width=32),
                             ReferenceWindowing(chunk_len=20), training=True) for s in range(2)]
    config = replace(tiny_model_config, backbone=replace(tiny_model_config.backbone, frozen=True),
                     fusion=replace(tiny_model_config.fusion, dropout=0.0))
    torch.manual_seed(0)
    template = build(config)
    features = [encode_recording(template, s) for s in silos]
    train = replace(TRAIN, optimizer="adam", lr=3e-3, targets_per_run=8, warmup_steps=0, schedule="constant")
    finals = {}
    for engine in ("loop", "batched"):
        fed = FederationConfig(scenario="sfl", rounds=2, local_steps=2, engine=engine)
        model = run_federation(copy.deepcopy(template), silos, None, fed, train, features=features, progress=False)
        finals[engine] = {k: v.detach().clone() for k, v in model.state_dict().items()}
    for name in finals["loop"]:
        torch.testing.assert_close(finals["batched"][name], finals["loop"][name], rtol=1e-4, atol=1e-5, msg=name)


# ------------------------------------------------------------------------------------------ testing


def test_evaluation_scores_every_frame_and_ignores_a_training_mask(model_factory):
    recording = labelled_recording(one_file([130, 95]), height=16, width=32)
    chunked = chunk_recording(recording, REFERENCE, training=True)
    unmasked = replace(chunked, extras={})
    model = model_factory("lttd")

    result, plain = evaluate(model, chunked), evaluate(model, unmasked)

    assert result.n_samples == recording.n_frames
    np.testing.assert_array_equal(result.predictions_rad, plain.predictions_rad)
    error = result.predictions_rad.astype(np.float64) - recording.steering_rad
    assert result.rmse == pytest.approx(float(np.sqrt(np.mean(error**2))))
    assert np.all(result.predictions_rad != 0)  # every frame predicted, not only every 5th


# ------------------------------------------------------------------------------- splits and silos


def official_split() -> DrivingRecording:
    """Three silo files of two sequences (60 + 70 frames) and a test file of two sequences."""
    episodes = []
    for silo in range(3):
        episodes += one_file([60, 70], f"train/{silo}.npz", split="train", silo=silo, group=f"s{silo}")
    return labelled_recording(episodes + one_file([80, 50], "test/test.npz", split="test", group="t"))


def test_chunking_after_the_split_keeps_test_frames_out_of_training_and_the_given_silos():
    recording = official_split()
    splits = split_episodes(recording, DataConfig(val_fraction=0.0))

    windowed = apply_windowing(splits, "reference", REFERENCE)

    train_frames = set(np.rint(windowed.train.steering_rad / SCALE).astype(int).tolist())
    test_frames = set(np.rint(windowed.test.steering_rad / SCALE).astype(int).tolist())
    assert not train_frames & test_frames and len(test_frames) == 130
    assert [b - a for a, b in windowed.train.episode_bounds()] == [100, 30] * 3
    assert [b - a for a, b in windowed.test.episode_bounds()] == [100, 30]
    assert TARGET_MASK in windowed.train.extras and TARGET_MASK not in windowed.test.extras
    assert resolve_scheme(windowed.train, "condition") == GIVEN
    parts = partition_episodes(windowed.train, 3, scheme=GIVEN)
    assert [p.tolist() for p in parts] == [[0, 1], [2, 3], [4, 5]]
    assert apply_windowing(splits, "sequence", REFERENCE) is splits  # the default changes nothing


def test_bad_windowing_values_name_the_field():
    with pytest.raises(ConfigError, match="data.windowing"):
        DataConfig(windowing="paper")
    with pytest.raises(ConfigError, match="data.reference_windowing.chunk_len"):
        load_config(RunConfig, None, ["data.reference_windowing.chunk_len=0"])
    with pytest.raises(ConfigError, match="data.reference_windowing.train_stride"):
        ReferenceWindowing(train_stride=0)


def test_federation_partition_accepts_given():
    assert FederationConfig(partition=GIVEN).partition == GIVEN


# ------------------------------------------------------------------------------------------ CLI


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["cll", "dfl"])
def test_ltfed_train_windowing_reference_end_to_end(tmp_path, scenario):
    net = rd.split_dataset(tmp_path / "root", silos=3, seqs_per_silo=2, test_seqs=1, frames=10)
    args = ["train", "--data", f"ltfed-split:{net}", "--windowing", "reference", *TINY_MODEL,
            "--set", "data.reader.image_height=16", "--set", "data.reader.image_width=32",
            "--set", "data.reference_windowing.chunk_len=8", "--set", "train.epochs=1",
            "--set", "train.runs_per_batch=2", "--set", "train.targets_per_run=8",
            "--set", f"data.cache_dir={tmp_path}/cache", "--out", str(tmp_path / "runs"), "--name", "ref",
            "--models", "lttd", "--no-progress", "--scenario", scenario]
    if scenario == "dfl":
        args += ["--topology", "synthetic:3", "--rounds", "1", "--local-steps", "1"]
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(args)
    text = out.getvalue()

    assert code == 0, text
    assert "reference windowing" in text and "chunks of up to 8 frames" in text
    run_dir = tmp_path / "runs" / "ref"
    assert json.loads((run_dir / "config.json").read_text())["data"]["windowing"] == "reference"
    results = json.loads((run_dir / "results.json").read_text())[0]
    assert results["test_ground_truth"]["n_samples"] == 10  # every test frame
    if scenario == "cll":  # `ltfed eval` re-cuts the test split the same way from config.json
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            assert main(["eval", str(run_dir), "--no-progress"]) == 0
        assert "(10 frames" in out.getvalue()
    if scenario == "dfl":
        assert "partition given (from the data's silo files)" in text
        metrics = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
        assert [m["round"] for m in metrics] == [1]
