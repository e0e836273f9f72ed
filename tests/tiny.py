"""Command-line overrides for a tiny model and world, shared by the end-to-end CLI tests, and the tiny
experiment budget (`--budget tiny`)."""

from ltfed.experiments.presets import Budget


TINY_MODEL = [
    "--set", "model.history_len=3",
    "--set", "model.backbone.embed_dim=16",
    "--set", "model.backbone.cnn_channels=[8, 8, 16, 16]",
    "--set", "model.fusion.hidden_dim=32",
    "--set", "model.fusion.slices=4",
    "--set", "model.fusion.joint_dim=32",
    "--set", "model.head_hidden_dim=16",
]
TINY_WORLD = [
    "--set", "data.world.n_episodes=6",
    "--set", "data.world.frames_per_episode=40",
    "--set", "data.world.height=16",  # WorldConfig's minimum
    "--set", "data.world.width=32",
]

# `ltfed experiment --budget tiny` in the tests (conftest.py registers it): table2 and decomposition
TINY_BUDGET = Budget(
    name="tiny", seeds=1,
    base={
        "data.world.n_episodes": 12, "data.world.frames_per_episode": 40,
        "data.world.height": 16, "data.world.width": 32,
        "model.history_len": 3, "model.head_hidden_dim": 16,
        "model.backbone.frozen": True, "model.backbone.embed_dim": 16, "model.backbone.cnn_channels": [8, 8, 16, 16],
        "model.backbone.resnet_channels": [8, 8, 16], "model.backbone.mobilenet_width_mult": 0.25,
        "model.fusion.hidden_dim": 32, "model.fusion.slices": 4, "model.fusion.joint_dim": 32,
        "model.full_fusion.frames_dim": 4, "model.full_fusion.steering_dim": 3, "model.full_fusion.image_dim": 6,
        "model.full_fusion.joint_dim": 16,
        "train.epochs": 1, "train.runs_per_batch": 4, "train.targets_per_run": 8,
        "federation.topology": "synthetic:3", "federation.rounds": 2, "federation.local_steps": 1,
        "federation.monitor.eval_every": 2, "federation.monitor.checkpoint_every": 1,
    },
    note="`--budget tiny` (the test suite's): a 12 x 40-frame world on a 3-node synthetic topology.",
)


def run_cli(*args: str) -> tuple[int, str]:
    """`ltfed ARGS` in-process -> (exit code, what it printed)."""
    import contextlib
    import io

    from ltfed.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(list(args))
    return code, out.getvalue()


def train_tiny_run(root, models: str):
    """One in-process `ltfed train` of `models` (comma-separated) on the tiny world, 1 epoch -> its run
    directory root/runs/tiny (a few seconds)."""
    code, _ = run_cli("train", *TINY_WORLD, *TINY_MODEL, "--set", "train.epochs=1", "--set", "train.runs_per_batch=4",
                      "--set", "train.targets_per_run=8", "--set", f"data.cache_dir={root}/cache",
                      "--out", str(root / "runs"), "--name", "tiny", "--models", models, "--no-progress")
    assert code == 0
    return root / "runs" / "tiny"
