"""Closed-loop driving in the embedded world: the camera renders where the car is, the model's steering moves
it, departures are counted and corrected; the command line writes the report, plot and animations."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ltfed.data.world import WorldConfig, episode_scene, generate_episode, render_view
from ltfed.deploy.drive import DriveConfig, drive_episode, drive_summary, recorded_drive
from ltfed.errors import ConfigError
from tiny import run_cli, train_tiny_run

WORLD = WorldConfig(seed=3, n_episodes=2, frames_per_episode=60, height=24, width=48, fps=5.0)


class Constant:
    """A predictor that always steers `angle` and records what it was shown."""

    def __init__(self, angle: float) -> None:
        self.angle, self.frames, self.resets = angle, [], 0

    def reset(self) -> None:
        self.resets += 1

    def step(self, frame, previous_steering_rad=None):
        assert previous_steering_rad is None  # driving by itself: its own history
        self.frames.append(frame)
        return self.angle


def test_the_camera_renders_the_frame_the_recording_holds_from_the_same_place():
    # no jitter, sensor noise or rain: what differs between two renders is then only where the car is
    still = WorldConfig(**{**WORLD.__dict__, "camera_jitter_deg": 0.0, "sensor_noise_levels": 0.0,
                           "weathers": ("clear",)})
    recorded = generate_episode(still, 0)
    scene = episode_scene(still, 0)
    lane = -0.5 * still.lane_width_m
    for t in (20, 40, 59):
        s, offset = recorded["extras"]["distance_m"][t], recorded["extras"]["lateral_offset_m"][t] + lane
        heading = recorded["extras"]["heading_error_rad"][t]

        here = render_view(scene, float(s), float(offset), float(heading), still).astype(int)
        elsewhere = render_view(scene, float(s), float(offset) + 1.0, float(heading), still).astype(int)

        assert np.abs(here - recorded["frames"][t]).max() <= 1  # float rounding of the distance, at most
        assert np.abs(elsewhere - recorded["frames"][t]).mean() > 2.0


def test_steering_straight_on_a_curvy_road_leaves_the_lane_and_is_put_back():
    limit = 0.5 * WORLD.lane_width_m
    log = drive_episode(Constant(0.0), WORLD, 0)

    assert len(log.distance_m) == WORLD.frames_per_episode
    assert np.all(np.diff(log.distance_m) > 0)  # the car moves on
    summary = drive_summary([log])
    assert summary["interventions"] >= 1 and summary["interventions_per_km"] > 0
    # every recorded frame is inside the lane: a departure is corrected before the next frame
    assert summary["max_abs_offset_m"] <= limit + 1e-9
    assert summary["mean_distance_to_first_intervention_m"] == pytest.approx(log.interventions_at_m[0])


def test_the_steering_angle_moves_the_car_and_a_mirrored_episode_is_driven_mirrored():
    mirrored = WorldConfig(**{**WORLD.__dict__, "mirrored_fraction": 1.0})
    lefts = [drive_episode(Constant(0.2), world, 0, DriveConfig(departure_offset_m=100.0))
             for world in (WORLD, mirrored)]

    plain, flipped = (np.asarray(log.lateral_offset_m[:8]) for log in lefts)
    assert plain[-1] - plain[0] > 0.3  # steering left moves the car left
    assert flipped[-1] - flipped[0] < -0.3  # a left turn in the mirror is a right turn on the road


def test_a_drive_is_deterministic_and_every_model_sees_the_same_streams():
    first, second = Constant(0.05), Constant(0.05)
    a = drive_episode(first, WORLD, 1, DriveConfig(keep_frames=5))
    b = drive_episode(second, WORLD, 1, DriveConfig(keep_frames=5))

    assert a.lateral_offset_m == b.lateral_offset_m
    np.testing.assert_array_equal(np.stack(first.frames), np.stack(second.frames))
    assert len(a.frames) == 5 and first.resets == 1 + len(a.interventions_at_m)


def test_the_recorded_driver_keeps_its_lane():
    summary = drive_summary([recorded_drive(WORLD, e) for e in range(WORLD.n_episodes)])

    assert summary["interventions"] == 0 and summary["mean_abs_offset_m"] < 0.5


def test_the_noise_free_expert_drives_without_intervention_and_scores_full_autonomy():
    from ltfed.deploy.drive import ExpertDriver

    logs = [drive_episode(ExpertDriver(), WORLD, e) for e in range(WORLD.n_episodes)]
    summary = drive_summary(logs)

    assert summary["interventions"] == 0 and summary["autonomy_pct"] == 100.0
    assert summary["mean_distance_between_interventions_m"] is None  # never needed: no finite mean
    assert summary["completion_before_first_intervention"] == 1.0
    assert summary["steering_rmse_vs_pursuit_rad"] < 1e-12  # it is the command the error is measured against
    assert summary["max_abs_offset_m"] < 0.5


def test_the_closed_loop_metrics_follow_their_definitions():
    from ltfed.deploy.drive import DriveLog

    # 100 frames at 0.5 s over 1 km, interventions at 250 m and 600 m
    log = DriveLog(episode=0, dt_s=0.5, distance_m=list(np.linspace(0.0, 1000.0, 100)),
                   lateral_offset_m=[0.1] * 50 + [-0.3] * 50, heading_error_rad=[0.02] * 100,
                   steering_rad=[0.01 * (k % 2) for k in range(100)], driver_command_rad=[0.0] * 100,
                   interventions_at_m=[250.0, 600.0])
    summary = drive_summary([log])

    assert summary["interventions_per_km"] == pytest.approx(2.0)
    assert summary["mean_distance_between_interventions_m"] == pytest.approx(500.0)
    assert summary["autonomy_pct"] == pytest.approx(100 * (1 - 2 * 6.0 / 50.0))
    assert summary["completion_before_first_intervention"] == pytest.approx(0.25)
    assert summary["mean_abs_offset_m"] == pytest.approx(0.2) and summary["max_abs_offset_m"] == pytest.approx(0.3)
    assert summary["mean_abs_heading_error_rad"] == pytest.approx(0.02)
    # an angle alternating 0, 0.01 has second differences of 0.02 rad every frame: 0.02 / 0.5² rad/s²
    assert summary["steering_jerk_rad_s2"] == pytest.approx(0.02 / 0.25)


# ------------------------------------------------------------------------------ the command line


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A tiny trained run of lttd, constant (a few seconds)."""
    return train_tiny_run(tmp_path_factory.mktemp("run"), "lttd,constant")


_cli = run_cli


@pytest.mark.slow
def test_drive_writes_the_report_the_plot_and_an_animation_per_driver(run_dir):
    code, stdout = _cli("drive", str(run_dir), "--episodes", "1", "--animation-frames", "6", "--no-progress")

    assert code == 0 and "| recorded driver |" in stdout and "| lttd |" in stdout
    folder = run_dir / "drive"
    report = json.loads((folder / "drive.json").read_text())
    assert set(report["drivers"]) == {"recorded driver", "noise-free expert", "lttd", "constant"}
    assert len(report["episodes"]) == 1
    for name in ("recorded driver", "noise-free expert", "lttd", "constant"):
        assert report["drivers"][name]["summary"]["frames"] == 40
    assert (folder / "lateral_offset.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for name in ("lttd", "constant"):
        gif = (folder / f"{name}.gif").read_bytes()
        assert gif[:6] == b"GIF89a"
    assert "| lttd |" in (folder / "drive.md").read_text()
    # the reference drivers first, then the models in the order the run trained them; one drive: no ± column
    assert list(report["drivers"]) == ["recorded driver", "noise-free expert", "lttd", "constant"]
    assert "±" not in (folder / "drive.md").read_text()


@pytest.mark.slow
def test_driving_on_onnxruntime_matches_driving_on_torch(run_dir, tmp_path):
    pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    assert _cli("export", str(run_dir), "--model", "lttd")[0] == 0

    _cli("drive", str(run_dir), "--model", "lttd", "--episodes", "1", "--animation-frames", "0",
         "--out", str(tmp_path / "torch"), "--no-progress")
    _cli("drive", str(run_dir), "--model", "lttd", "--episodes", "1", "--animation-frames", "0",
         "--backend", "onnxruntime", "--out", str(tmp_path / "onnx"), "--no-progress")

    torch_run, onnx_run = (json.loads((tmp_path / b / "drive.json").read_text())["drivers"]["lttd"]["summary"]
                           for b in ("torch", "onnx"))
    assert onnx_run["interventions"] == torch_run["interventions"]
    assert onnx_run["mean_abs_offset_m"] == pytest.approx(torch_run["mean_abs_offset_m"], abs=1e-4)


def test_drive_refuses_a_run_on_recorded_data_and_a_bad_episode_count(tmp_path, capsys):
    from ltfed.config import to_dict
    from ltfed.run.pipeline import drive_run
    from ltfed.run.config import RunConfig

    run = tmp_path / "real"
    run.mkdir()
    config = to_dict(RunConfig())
    config["data"]["source"] = "folder:/data/drives"
    (run / "config.json").write_text(json.dumps(config))
    for suffix in (".safetensors", ".json"):
        (run / f"lttd{suffix}").write_text("{}")

    with pytest.raises(ConfigError, match="needs the embedded world"):
        drive_run(run)
    with pytest.raises(ConfigError, match="--episodes"):
        drive_run(run, episodes=0)


@pytest.mark.slow
def test_the_departure_threshold_can_be_set_and_is_checked(run_dir, tmp_path):
    code, _ = _cli("drive", str(run_dir), "--model", "constant", "--episodes", "1", "--animation-frames", "0",
                   "--departure-offset", "0.5", "--out", str(tmp_path / "tight"), "--no-progress")
    tight = json.loads((tmp_path / "tight" / "drive.json").read_text())
    _cli("drive", str(run_dir), "--model", "constant", "--episodes", "1", "--animation-frames", "0",
         "--out", str(tmp_path / "lane"), "--no-progress")
    lane = json.loads((tmp_path / "lane" / "drive.json").read_text())

    assert code == 0 and tight["departure_offset_m"] == 0.5 and lane["departure_offset_m"] == 1.75
    assert (tight["drivers"]["constant"]["summary"]["interventions"]
            >= lane["drivers"]["constant"]["summary"]["interventions"])
    assert tight["drivers"]["constant"]["summary"]["max_abs_offset_m"] <= 0.5 + 1e-9
    with pytest.raises(ConfigError, match="--departure-offset"):
        from ltfed.run.pipeline import drive_run

        drive_run(run_dir, departure_offset_m=-1.0)
