"""Draws one participant's Lunar Lander with viser scene nodes (not images).

The world is the env's: x in [0, W = 20 m], y in [0, H = 13.33 m], drawn in viser's x-y plane
(z = 0) and looked at from z = CAMERA_Z with a narrow field of view, which looks flat (viser
1.1.1 has no orthographic camera). Terrain and flags are sent once per episode; each frame
moves the lander by position / wxyz inside ``client.atomic()`` and then flushes. Its two legs
(separate bodies in Box2D) are its children, posed in its frame and sent again only when that
pose has moved past ``LEG_TOLERANCE_M`` / ``LEG_TOLERANCE_RAD`` (a leg jiggling against its
joint's limit sends nothing; touch-downs and hard thrust move them), and a flame's visibility is
flipped only when it changes. Each message costs the server's viser thread its encoding and send
for every page, so a frame of about 2.5 messages instead of six is what lets one process serve
more participants (``bench --sections load``). The bodies' poses go through ``set_pose``, not
viser's setters: those compare every new value with ``np.allclose`` (about 38 us each, the
largest part of a frame's drawing at 8 participants, where the page threads held the GIL a fifth
of the time), and here the caller already knows what moved.

Nothing stops the lander from climbing above the view (holding Up takes it 30 m high, the view
shows about 15 m): while its body is out of the top of the view, a marker in its colour sits at
the top edge above it with its height over the pad, so the participant knows where it is.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import viser
from gymnasium.envs.box2d.lunar_lander import (
    LANDER_POLY,
    LEG_H,
    LEG_W,
    SCALE,
    SIDE_ENGINE_AWAY,
    SIDE_ENGINE_HEIGHT,
)

from study_server.lander.env import H, W
from study_server.web.viser_internals import queue_pose

CAMERA_Z = 80.0  # m: far enough that the perspective is negligible
MIN_FOV = 0.19  # rad: shows 15.2 m vertically from CAMERA_Z, the world's 13.33 m with a margin
MARGIN = 1.06  # the world plus 6 % fits the window whatever its aspect
CENTER = (W / 2, H / 2)

SKY = (10, 10, 18)
EDGE = (70, 70, 90)  # the screen's left and right edges (leaving them ends the episode)
EDGE_W = 0.06  # m
GROUND = (215, 215, 215)
LANDER = (128, 102, 230)
LEG = (110, 90, 205)
POLE = (235, 235, 235)
FLAG = (204, 204, 0)
FLAME = (255, 140, 30)
AMBIENT = 2.6  # with tone mapping, about this shows a mesh at its own colour

# Draw order along z (towards the camera), so nothing z-fights.
Z_EDGE, Z_GROUND, Z_FLAG, Z_LEG, Z_LANDER, Z_MARKER = -0.1, 0.0, 0.05, 0.1, 0.2, 0.3
FLAG_POLE_H = 50 / SCALE  # as gymnasium draws them
FLAG_W, FLAG_H = 25 / SCALE, 10 / SCALE
POLE_W = 0.06  # m


def fit_fov(aspect: float) -> float:
    """Vertical field of view (rad) showing the whole world (with MARGIN) at this aspect."""
    half_h = max(H * MARGIN / 2, W * MARGIN / (2 * max(aspect, 1e-3)))
    return max(MIN_FOV, 2 * math.atan(half_h / CAMERA_Z))


def view_top(aspect: float) -> float:
    """The height (m) of the top edge of the view at this aspect (the camera is fit_fov's)."""
    return CENTER[1] + CAMERA_Z * math.tan(fit_fov(aspect) / 2)


# The edge marker of a lander above the view: a triangle pointing up, its tip MARKER_INSET below
# the top edge, shown once the body's lowest point (BODY_BOTTOM below its centre) is out of view.
_MARKER = [(-0.3, -0.5), (0.3, -0.5), (0.0, 0.0)]
MARKER_INSET = 0.15  # m
BODY_BOTTOM = -min(y for _, y in LANDER_POLY) / SCALE  # 0.33 m


def quat_z(angle: float) -> tuple[float, float, float, float]:
    """wxyz of a rotation by ``angle`` (rad, counter-clockwise) in the x-y plane."""
    return (math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2))


# A leg's pose in the body's frame is sent again only once it moved more than these (m, rad) from
# the pose sent: a pixel of the view is 1.5-2 cm, so the legs look the same, and the jiggle of a
# leg against its joint's limit sends nothing (random play moves a leg past them in about one
# frame in eight).
LEG_TOLERANCE_M, LEG_TOLERANCE_RAD = 0.01, 0.01


def leg_in_body_frame(
    cos_a: float, sin_a: float, dx: float, dy: float, da: float
) -> tuple[float, float, float]:
    """A leg's (x, y, angle) in the frame of a body at angle a (``cos_a``, ``sin_a``), from its
    offset (``dx``, ``dy``, ``da``) in the world."""
    return (cos_a * dx + sin_a * dy, -sin_a * dx + cos_a * dy, da)


def set_pose(
    node: Any,
    position: tuple[float, float, float] | None,
    wxyz: tuple[float, float, float, float] | None,
) -> None:
    """``node.position = position`` and ``node.wxyz = wxyz`` (None: unchanged), queueing the
    messages viser's setters queue, without their ``np.allclose`` check: the caller sends only
    what changed (tests/test_scene.py compares the two paths' messages)."""
    queue_pose(node, position, wxyz)


def moved(sent: tuple[float, float, float] | None, now: tuple[float, float, float]) -> bool:
    """Whether a leg at ``now`` has moved past the tolerances from the pose ``sent`` (None: none
    sent yet)."""
    return (
        sent is None
        or abs(now[0] - sent[0]) > LEG_TOLERANCE_M
        or abs(now[1] - sent[1]) > LEG_TOLERANCE_M
        or abs(now[2] - sent[2]) > LEG_TOLERANCE_RAD
    )


def _fan(points: Sequence[tuple[float, float]], z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of a convex polygon as a triangle fan."""
    v = np.array([(x, y, z) for x, y in points], dtype=np.float32)
    f = np.array([(0, i, i + 1) for i in range(1, len(points) - 1)], dtype=np.uint32)
    return v, f


def ground_mesh(polyline: Sequence[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """The area between y = 0 and the terrain polyline, two triangles per chunk."""
    verts, faces = [], []
    for (x1, y1), (x2, y2) in zip(polyline[:-1], polyline[1:], strict=True):
        i = len(verts)
        verts += [(x1, 0.0, 0.0), (x1, y1, 0.0), (x2, y2, 0.0), (x2, 0.0, 0.0)]
        faces += [(i, i + 2, i + 1), (i, i + 3, i + 2)]
    return np.array(verts, dtype=np.float32), np.array(faces, dtype=np.uint32)


# Flames in the lander's frame (m). A "push left" (side = -1) fires the thruster on the right
# side, pointing right, as gymnasium's particles do; "push right" is its mirror image.
_MAIN_FLAME = [(-0.22, -0.36), (0.0, -1.15), (0.22, -0.36)]
_SIDE_X = SIDE_ENGINE_AWAY / SCALE + 0.17
_SIDE_Y = SIDE_ENGINE_HEIGHT / SCALE - 0.12
_RIGHT_FLAME = [(_SIDE_X, _SIDE_Y - 0.1), (_SIDE_X + 0.45, _SIDE_Y), (_SIDE_X, _SIDE_Y + 0.1)]


def configure_server(server: viser.ViserServer, panel_width_px: int, control_width: str) -> None:
    """The look every page of ``server`` starts with: no viser chrome, the panel docked beside
    the play area, and a first frame that already shows the world (before the per-client camera
    arrives)."""
    server.gui.configure_theme(
        show_logo=False, show_share_button=False, control_width=control_width
    )
    server.gui.main_panel.dock_right()
    server.gui.main_panel.set_width(panel_width_px)
    cam = server.initial_camera
    cam.up = (0.0, 1.0, 0.0)
    cam.position = (CENTER[0], CENTER[1], CAMERA_Z)
    cam.look_at = (CENTER[0], CENTER[1], 0.0)
    cam.fov = fit_fov(16 / 9)


def configure_client(client: viser.ClientHandle) -> None:
    """Fixed flat camera on the world and a plain look; the page blocks camera input."""
    client.scene.configure_default_lights(enabled=False, cast_shadow=False)
    client.scene.configure_environment_map(hdri=None)
    # Ambient light only: meshes show their own colours, unshaded.
    client.scene.add_light_ambient("/light", intensity=AMBIENT)
    client.scene.set_background_image(np.full((2, 2, 3), SKY, dtype=np.uint8))
    camera = client.camera
    camera.up_direction = (0.0, 1.0, 0.0)
    camera.position = (CENTER[0], CENTER[1], CAMERA_Z)
    camera.look_at = (CENTER[0], CENTER[1], 0.0)
    camera.fov = fit_fov(camera.aspect)
    camera.near, camera.far = 1.0, 500.0


# Every node: flat, both sides drawn, no shadows, and the toon material, which costs about 30 %
# less per pixel than "standard" on a software-rendered page and shows the same flat colours
# under our single ambient light.
_LOOK = {"side": "double", "cast_shadow": False, "receive_shadow": False, "material": "toon3"}


def _mesh(scene: Any, name: str, v: np.ndarray, f: np.ndarray, color, **kw) -> Any:
    return scene.add_mesh_simple(name, v, f, color=color, **_LOOK, **kw)


def _box(scene: Any, name: str, color, dimensions, **kw) -> Any:
    return scene.add_box(name, color=color, dimensions=dimensions, **_LOOK, **kw)


class SceneRenderer:
    """The scene nodes of one client; call from one thread at a time."""

    def __init__(self, client: viser.ClientHandle):
        self.client = client
        scene = client.scene
        # The sky is the background (a full-window sky mesh halves the frame rate of a
        # software-rendered page: its cost is per pixel); thin lines mark the screen's sides.
        for i, x in enumerate((0.0, W)):
            _box(scene, f"/edge{i}", EDGE, (EDGE_W, H, 0.01), position=(x, H / 2, Z_EDGE))
        v, f = _fan([(x / SCALE, y / SCALE) for x, y in LANDER_POLY])
        self.lander = _mesh(scene, "/lander", v, f, LANDER, visible=False)
        leg_box = (2 * LEG_W / SCALE, 2 * LEG_H / SCALE, 0.05)
        # Children of /lander, posed in its frame: most frames move the body alone (its two
        # messages), a leg only once it has moved past the tolerances.
        self.legs = [_box(scene, f"/lander/leg{i}", LEG, leg_box) for i in (0, 1)]
        self._leg_rel: list[tuple[float, float, float] | None] = [None, None]
        self._body: tuple[Any, Any] = (None, None)  # the body's last sent position and wxyz
        # Children of /lander: they move with it, only their visibility ever changes.
        v, f = _fan(_MAIN_FLAME, -0.05)
        self.main_flame = _mesh(scene, "/lander/main_flame", v, f, FLAME, visible=False)
        v, f = _fan(_RIGHT_FLAME, -0.05)
        mirrored = v * np.array([-1.0, 1.0, 1.0], dtype=np.float32)
        self.side_flames = {
            -1: _mesh(scene, "/lander/flame_push_left", v, f, FLAME, visible=False),
            +1: _mesh(scene, "/lander/flame_push_right", mirrored, f, FLAME, visible=False),
        }
        v, f = _fan(_MARKER)
        self.marker = _mesh(scene, "/above_view", v, f, LANDER, visible=False)
        # A child: moves and hides with the marker; only its text changes (whole metres).
        self.marker_label = scene.add_label(
            "/above_view/height", "", position=(0.0, -0.6, 0.0), anchor="top-center",
            font_screen_scale=1.3,
        )  # fmt: skip
        self._main_on = False
        self._side = 0
        self._bodies_visible = False
        self._marker_on = False
        self._height_text = ""
        self._pad_y = 0.0
        self._view_top = view_top(16 / 9)  # until the page reports its size (set_aspect)
        self.terrain_key: object = None
        self.frames_drawn = 0

    def set_aspect(self, aspect: float) -> None:
        """The page's canvas aspect (the camera is refit to it): where the top edge is."""
        self._view_top = view_top(aspect)

    def set_terrain(
        self,
        polyline: Sequence[tuple[float, float]],
        flag_x: tuple[float, float],
        pad_y: float,
        key: object = None,
    ) -> None:
        """Ground and flags of an episode; a no-op when ``key`` is the one already drawn."""
        if key is not None and key == self.terrain_key:
            return
        self.terrain_key = key
        self._pad_y = pad_y
        scene = self.client.scene
        v, f = ground_mesh([(float(x), float(y)) for x, y in polyline])
        v[:, 2] = Z_GROUND
        _mesh(scene, "/ground", v, f, GROUND)
        for i, x in enumerate(flag_x):
            pole = (x, pad_y + FLAG_POLE_H / 2, Z_FLAG)
            _box(scene, f"/flag{i}/pole", POLE, (POLE_W, FLAG_POLE_H, 0.02), position=pole)
            top = pad_y + FLAG_POLE_H
            v, f = _fan([(x, top), (x, top - FLAG_H), (x + FLAG_W, top - FLAG_H / 2)], Z_FLAG)
            _mesh(scene, f"/flag{i}/cloth", v, f, FLAG)
        self.client.flush()

    def draw(
        self,
        lander: tuple[float, float, float],
        legs: Sequence[tuple[float, float, float]],
        main_on: bool,
        side: int,
    ) -> None:
        """Move the bodies to one frame's poses; one atomic batch, flushed at once."""
        with self.client.atomic():
            x, y, a = lander
            position, wxyz = (x, y, Z_LANDER), quat_z(a)
            set_pose(
                self.lander,
                position if position != self._body[0] else None,
                wxyz if wxyz != self._body[1] else None,
            )
            self._body = (position, wxyz)
            c, s = math.cos(a), math.sin(a)
            for i, (lx, ly, la) in enumerate(legs):
                rel = leg_in_body_frame(c, s, lx - x, ly - y, la - a)
                if moved(self._leg_rel[i], rel):
                    self._leg_rel[i] = rel
                    set_pose(self.legs[i], (rel[0], rel[1], Z_LEG - Z_LANDER), quat_z(rel[2]))
            self.set_bodies_visible(True)
            if main_on != self._main_on:
                self._main_on = main_on
                self.main_flame.visible = main_on
            if side != self._side:
                if self._side in self.side_flames:
                    self.side_flames[self._side].visible = False
                if side in self.side_flames:
                    self.side_flames[side].visible = True
                self._side = side
            self._mark_above_view(x, y)
        self.client.flush()
        self.frames_drawn += 1

    def _mark_above_view(self, x: float, y: float) -> None:
        top = self._view_top
        above = y - BODY_BOTTOM > top
        if above:
            mx = min(max(x, 0.5), W - 0.5)
            self.marker.position = (mx, top - MARKER_INSET, Z_MARKER)
            text = f"{y - self._pad_y:.0f} m up"
            if text != self._height_text:
                self._height_text = text
                self.marker_label.text = text
        self._show_marker(above)

    def _show_marker(self, on: bool) -> None:
        if on != self._marker_on:
            self._marker_on = on
            self.marker.visible = on

    def set_bodies_visible(self, visible: bool) -> None:
        """Show or hide the lander (hidden before the first frame, and outside the game)."""
        if visible == self._bodies_visible:
            return
        self._bodies_visible = visible
        self.lander.visible = visible  # its legs and flames with it
        if not visible:
            self._show_marker(False)

    def flames_off(self) -> None:
        """Between episodes no engine burns, whatever the last frame showed."""
        if self._main_on:
            self._main_on = False
            self.main_flame.visible = False
        if self._side in self.side_flames:
            self.side_flames[self._side].visible = False
        self._side = 0
        self.client.flush()
