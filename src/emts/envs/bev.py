"""The bird's-eye view in the true ego frame, at one scale in every channel.

MetaDrive 0.4.3's ``TopDownMultiChannel`` has three geometry faults that matter to a learner:

* the road and vehicle channels (0, 2-4) are rotated by ``90 + heading`` degrees on a canvas
  whose y axis already points up (``WorldSurface.pos2pix`` flips it), so the view comes out
  rotated by twice the ego's world heading: right on a highway heading east, wrong in every
  curve of the roundabout and after every turn at the intersection;
* the ego-history channel (1) is drawn at ``resolution / distance`` px/m while the other
  channels show ``2 * distance`` metres across, so it is at twice their scale; and it is
  mirrored left-right once the heading is not 0 (a right turn's past path shows on the left).

:class:`EgoFrameTopDown` fixes all three without touching site-packages: the window rotates by
``90 - heading`` and the history is redrawn in the ego frame at the road's scale. With the scenarios' ``distance
= 30`` every channel then shows 60 m x 60 m around the ego at 1.4 px/m, forward up, left left
(see :func:`ego_to_pixel`). ``tests/test_envs_bev.py`` checks lane centres and past positions
against the simulator's own coordinates in curves.
"""

from __future__ import annotations

import numpy as np

VIEW_PX = 84
VIEW_M = 60.0  # metres across the view: 2 * MetaDrive's "distance" (30 in every scenario)
PX_PER_M = VIEW_PX / VIEW_M
CENTER_PX = VIEW_PX / 2.0


def ego_to_pixel(xy: np.ndarray, px_per_m: float = PX_PER_M, center_px: float = CENTER_PX
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame points ``[..., 2]`` (x forward, y left, metres) -> (row, col) pixels of the view
    (defaults: the scenarios' 84 px over 60 m)."""
    xy = np.asarray(xy, dtype=np.float64)
    return center_px - px_per_m * xy[..., 0], center_px - px_per_m * xy[..., 1]


def world_to_ego(points: np.ndarray, position: np.ndarray, heading: float) -> np.ndarray:
    """World points ``[..., 2]`` (m) -> ego frame (x forward, y left) of a vehicle at ``position``
    with world heading ``heading`` (rad, counter-clockwise from +x)."""
    d = np.asarray(points, dtype=np.float64) - np.asarray(position, dtype=np.float64)
    c, s = np.cos(heading), np.sin(heading)
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def _classes():
    """Build the subclasses lazily: importing MetaDrive (and pygame) is slow and needs the
    headless set-up of :mod:`emts.envs.offline` first."""
    from metadrive.envs.top_down_env import TopDownMetaDrive
    from metadrive.obs.top_down_obs_impl import ObservationWindow, ObservationWindowMultiChannel
    from metadrive.obs.top_down_obs_multi_channel import TopDownMultiChannel
    from metadrive.utils import import_pygame

    pygame, _ = import_pygame()

    class EgoFrameWindow(ObservationWindow):
        def _rotate(self, heading):
            # The canvas has y up (pos2pix flips it): heading h points at +h on screen, and a
            # counter-clockwise turn by 90 - h brings it to "up".
            scale = self.canvas_uncropped.get_size()[0] / self.canvas_rotate.get_size()[0]
            return pygame.transform.rotozoom(self.canvas_rotate, 90.0 - np.rad2deg(heading), scale)

    class EgoFrameWindowMultiChannel(ObservationWindowMultiChannel):
        def __init__(self, names, max_range, resolution):
            super().__init__(names, max_range, resolution)
            for key, sub in list(self.sub_observations.items()):
                fixed = EgoFrameWindow(max_range=sub.max_range, resolution=sub.resolution)
                self.sub_observations[key] = fixed

    class EgoFrameTopDown(TopDownMultiChannel):
        """MetaDrive's multi-channel view with the window rotation fixed and the history redrawn."""

        def draw_scene(self):
            ret = super().draw_scene()
            # MetaDrive's history is mirrored left-right in curves; redraw it in the ego frame.
            vehicle = self.engine.agents[next(iter(self.engine.agents))]
            pos, heading = np.asarray(vehicle.position, dtype=np.float64), float(vehicle.heading_theta)
            self.canvas_past_pos.fill((0, 0, 0))
            idx = self._get_stack_indices(len(self.stack_past_pos))
            past = world_to_ego(np.array([self.stack_past_pos[i] for i in idx], dtype=np.float64), pos, heading)
            # the road and vehicle windows show 2 * max_distance metres across
            rows, cols = ego_to_pixel(past, self.resolution[0] / (2.0 * self.max_distance), self.resolution[0] / 2.0)
            for r, c in zip(np.rint(rows).astype(int), np.rint(cols).astype(int)):
                if 0 <= r < self.resolution[1] and 0 <= c < self.resolution[0]:
                    self.canvas_past_pos.fill((255, 255, 255), ((int(c), int(r)), (1, 1)))  # surface is [x=col, y=row]
            return ret

        def init_obs_window(self):
            names = [n for n in self.CHANNEL_NAMES if n != "past_pos"]
            self.obs_window = EgoFrameWindowMultiChannel(names, (self.max_distance, self.max_distance),
                                                         self.resolution)

    class EgoFrameTopDownMetaDrive(TopDownMetaDrive):
        def get_single_observation(self, _=None):
            c = self.config
            return EgoFrameTopDown(c["vehicle_config"], onscreen=c["use_render"], clip_rgb=c["norm_pixel"],
                                   frame_stack=c["frame_stack"], post_stack=c["post_stack"],
                                   frame_skip=c["frame_skip"], resolution=(c["resolution_size"],) * 2,
                                   max_distance=c["distance"])

    return EgoFrameTopDown, EgoFrameTopDownMetaDrive


def ego_frame_metadrive_class():
    """The MetaDrive env class whose observation is :class:`EgoFrameTopDown`."""
    return _classes()[1]
