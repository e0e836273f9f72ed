"""`DrivingRecording.content_key`: what ranks compare to know they read the same data."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ltfed.data.world import WorldConfig, generate_world

SMALL = WorldConfig(n_episodes=3, frames_per_episode=12, height=16, width=32)


def test_the_same_data_has_the_same_key_and_other_data_another():
    one = generate_world(SMALL)
    assert one.content_key() == generate_world(SMALL).content_key()
    assert one.content_key() != generate_world(replace(SMALL, seed=1)).content_key()


def test_the_key_sees_labels_episodes_and_sampled_frames():
    base = generate_world(SMALL)
    key = base.content_key()
    steering = base.steering_rad.copy()
    steering[5] += 1e-3
    assert replace(base, steering_rad=steering).content_key() != key
    frames = base.frames.copy()
    frames[0, 0, 0, 0] ^= 1  # the first frame is always among the sampled ones
    assert replace(base, frames=frames).content_key() != key
    assert replace(base, frames=np.ascontiguousarray(base.frames[:, :, ::-1])).content_key() != key
