"""The scene a page is sent each frame: what it costs in messages, and that it shows the env."""

from __future__ import annotations

import math

import numpy as np
import pytest
import viser

from study_server.lander.env import AveLunarLander
from study_server.server.game_loop import read_pose
from study_server.web.scene import (
    LEG_TOLERANCE_M,
    LEG_TOLERANCE_RAD,
    SceneRenderer,
    quat_z,
    set_pose,
)


@pytest.fixture
def counted():
    """A real viser server's scene (the broadcast one: the same API a client's has) and the
    names of the messages it queues."""
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    sent: list[str] = []
    ws = server._websock_server
    queue = ws.queue_message

    def counting(message):
        sent.append(type(message).__name__)
        return queue(message)

    ws.queue_message = counting
    try:
        yield SceneRenderer(server), sent
    finally:
        server.stop()


def _episode(seed: int, steps: int = 300):
    """Poses of an episode of random actions (touch-downs included, where the legs move)."""
    env = AveLunarLander()
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(int(rng.integers(0, env.action_space.n)))
        yield read_pose(env)
        if terminated or truncated:
            return


def test_a_frame_in_flight_moves_the_body_alone(counted):
    """Each message costs viser's thread its encoding and send per page: six per frame (body and
    two legs, position and orientation each) held 8 participants in one process to p99 45 ms
    (``bench --sections load``). The legs are the body's children and are sent when they move."""
    renderer, sent = counted
    per_frame = []
    for seed in range(4):
        for p in _episode(seed):
            n = len(sent)
            renderer.draw(p[:3], [p[3:6], p[6:9]], False, 0)
            per_frame.append(len(sent) - n)
    assert len(per_frame) > 200
    assert np.mean(per_frame) <= 3.0, np.bincount(per_frame)


def _angle(wxyz) -> float:
    w, _, _, z = wxyz
    return 2 * math.atan2(z, w)


def test_the_legs_are_drawn_where_the_env_has_them(counted):
    """The body's pose composed with a leg's (as three.js composes a child's) is the env's leg
    pose to within the tolerances, in flight and on the ground."""
    renderer, _ = counted
    worst_m = worst_rad = 0.0
    for seed in range(4):
        for p in _episode(seed):
            renderer.draw(p[:3], [p[3:6], p[6:9]], False, 0)
            x, y, _ = renderer.lander.position
            a = _angle(renderer.lander.wxyz)
            for leg, (lx, ly, la) in zip(renderer.legs, (p[3:6], p[6:9]), strict=True):
                rx, ry, _ = leg.position
                wx = x + math.cos(a) * rx - math.sin(a) * ry
                wy = y + math.sin(a) * rx + math.cos(a) * ry
                worst_m = max(worst_m, math.hypot(wx - lx, wy - ly))
                da = (a + _angle(leg.wxyz) - la + math.pi) % (2 * math.pi) - math.pi
                worst_rad = max(worst_rad, abs(da))
    assert worst_m <= math.sqrt(2) * LEG_TOLERANCE_M + 1e-4, worst_m
    assert worst_rad <= LEG_TOLERANCE_RAD + 1e-4, worst_rad


def test_set_pose_queues_the_messages_viser_setters_queue():
    """``set_pose`` skips viser's setters (their ``np.allclose`` per value was most of a frame's
    drawing): it must queue the same messages, owner stamp included, and leave the node's pose
    where the setters would."""
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    sent: list = []
    ws = server._websock_server
    queue = ws.queue_message
    ws.queue_message = lambda m: (sent.append(m), queue(m))[1]
    try:
        renderer = SceneRenderer(server)
        node = renderer.lander
        for position, wxyz in [((1.0, 2.0, 0.2), quat_z(0.3)), ((1.5, 2.5, 0.2), quat_z(-0.7))]:
            n = len(sent)
            node.position, node.wxyz = position, wxyz
            by_setters = sent[n:]
            set_pose(node, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))  # elsewhere, so both queue
            n = len(sent)
            set_pose(node, position, wxyz)
            ours = sent[n:]
            assert [vars(m) for m in ours] == [vars(m) for m in by_setters]
            assert [type(m) for m in ours] == [type(m) for m in by_setters]
            np.testing.assert_array_equal(node.position, position)
            np.testing.assert_array_equal(node.wxyz, wxyz)
        n = len(sent)
        set_pose(node, None, None)
        assert sent[n:] == []
    finally:
        server.stop()
