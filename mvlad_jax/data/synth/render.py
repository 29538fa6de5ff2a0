"""Camera images of the synthetic world by pinhole projection and the painter's algorithm (PIL polygons).

The ground (grass, sidewalks, road, junction boxes, lane markings, stop lines, zebra crossings) is a list of flat quads
in global coordinates, built once per scene; vehicles, pedestrians and signal gantries are cuboids built per keyframe
and drawn far to near with back faces culled. Everything is clipped against the camera's near plane. Signal lights
carry their colour on a wide LED bar under the gantry, braking vehicles light a full-width brake band, slow zones
start and end under coloured gates and crosswalks have beacons: tall, wide cues that stay visible at the small
resolutions the tiny model sees (ground markings shrink to sub-pixel lines beyond ~30 m).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from PIL import Image, ImageDraw

import mvlad_jax.data.synth.road as road
from mvlad_jax.data.synth.cameras import Camera, global_to_ego

SKY, GRASS = (150, 185, 220), (92, 118, 78)
ROAD, SIDEWALK, WHITE, YELLOW = (72, 72, 76), (165, 163, 155), (235, 235, 230), (225, 190, 40)
SLOW_ZONE = (165, 55, 45)  # red-surfaced school zone
ZONE_START, ZONE_END, BEACON = (255, 150, 20), (40, 110, 255), (255, 170, 0)
RED, GREEN, DIM = (255, 25, 25), (40, 255, 80), (45, 45, 45)
BRAKE_ON, BRAKE_OFF = (255, 20, 20), (110, 25, 25)
NEAR = 0.3  # near clipping plane, metres
VIEW_RADIUS = 160.0
_SUN = np.array([0.4, 0.3, 0.87]) / np.linalg.norm([0.4, 0.3, 0.87])


@dataclasses.dataclass(frozen=True)
class Cuboid:
  centre: tuple[float, float, float]  # global, the box's geometric centre
  yaw: float
  size: tuple[float, float, float]  # width, length, height
  colour: tuple[int, int, int]


def strip_quads(strip: road.Strip, lo: float, hi: float, step: float, offsets: tuple[float, float]) -> np.ndarray:
  """Quads [n, 4, 2] (x, y) covering lateral ``offsets`` (right, left) of ``strip`` over arc [lo, hi], ``step`` long."""
  s = np.arange(max(lo, strip.s_range[0]), min(hi, strip.s_range[1]) + 1e-6, step)
  if len(s) < 2:
    return np.zeros((0, 4, 2))
  right = strip.line.point(s, np.full_like(s, offsets[0]))
  left = strip.line.point(s, np.full_like(s, offsets[1]))
  return np.stack([right[:-1], right[1:], left[1:], left[:-1]], axis=1)


def _outside_boxes(quads: np.ndarray, boxes: list[road.Box2D]) -> np.ndarray:
  keep = np.ones(len(quads), bool)
  centres = quads.mean(axis=1)
  for box in boxes:
    keep &= ~box.contains(centres)
  return keep


def ground_quads(scene) -> tuple[np.ndarray, np.ndarray]:
  """The scene's static ground: (quads float64 [n, 4, 3] global, colours uint8 [n, 3]) in drawing order."""
  layers: list[tuple[np.ndarray, tuple[int, int, int]]] = []
  boxes = [j.box for j in scene.intersections]
  strips = scene.strips
  for strip in strips:
    for offsets in ((road.RIGHT_EDGE - road.SIDEWALK_WIDTH, road.RIGHT_EDGE),
                    (road.LEFT_EDGE, road.LEFT_EDGE + road.SIDEWALK_WIDTH)):
      quads = strip_quads(strip, *strip.s_range, 4.0, offsets)
      layers.append((quads[_outside_boxes(quads, boxes)], SIDEWALK))
  for strip in strips:
    layers.append((strip_quads(strip, *strip.s_range, 4.0, (road.RIGHT_EDGE, road.LEFT_EDGE)), ROAD))
  route_strip = road.Strip(scene.route, (0.0, scene.route.length))
  for start, end, _ in scene.zones:
    layers.append((strip_quads(route_strip, start, end, 2.0, (road.RIGHT_EDGE, road.CENTRE_LINE)), SLOW_ZONE))
  for box in boxes:
    layers.append((box.corners()[None], ROAD))
  for strip in strips:
    for offset, kind in road.MARKINGS:
      half = 0.1 if kind != "centre" else 0.15
      quads = strip_quads(strip, *strip.s_range, 2.0 if kind != "dashed" else 3.0, (offset - half, offset + half))
      keep = _outside_boxes(quads, boxes)
      if kind == "dashed":
        keep &= np.arange(len(quads)) % 3 == 0  # 3 m dashes, 6 m gaps
      layers.append((quads[keep], YELLOW if kind == "centre" else WHITE))
  for j in scene.intersections:
    layers.append((strip_quads(route_strip, j.s_stop - 0.5, j.s_stop, 0.5, (road.RIGHT_EDGE, road.CENTRE_LINE)), WHITE))
  for crosswalk in scene.crosswalks:
    lo, hi = crosswalk.s - crosswalk.width / 2, crosswalk.s + crosswalk.width / 2
    for lateral in np.arange(road.RIGHT_EDGE + 0.4, road.LEFT_EDGE - 0.3, 1.2):
      layers.append((strip_quads(road.Strip(scene.route, (lo, hi)), lo, hi, hi - lo, (lateral, lateral + 0.6)),
                     WHITE))
  quads = np.concatenate([q for q, _ in layers if len(q)])
  colours = np.concatenate([np.tile(np.array(c, np.uint8), (len(q), 1)) for q, c in layers if len(q)])
  return np.concatenate([quads, np.zeros(quads.shape[:2] + (1,))], axis=-1), colours


def scene_cuboids(scene, step: int) -> list[Cuboid]:
  """Agents and signal gantries at simulation step ``step``."""
  cuboids: list[Cuboid] = []
  for track in scene.tracks:
    w, l, h = track.size
    x, y = track.xy[step]
    yaw = float(track.yaw[step])
    if track.kind == "pedestrian":
      cuboids.append(Cuboid((x, y, 0.4 * h), yaw, (w, w * 0.6, 0.8 * h), track.colour))
      cuboids.append(Cuboid((x, y, 0.9 * h), yaw, (0.5 * w, 0.4 * w, 0.2 * h), (225, 185, 150)))
      continue
    clearance = 0.25
    cuboids.append(Cuboid((x, y, clearance + 0.5 * (h - clearance)), yaw, (w, l, h - clearance), track.colour))
    # Brake band across the rear, just behind the rear face.
    back = np.array([x, y]) - (0.5 * l + 0.03) * np.array([np.cos(yaw), np.sin(yaw)])
    band = BRAKE_ON if track.braking[step] else BRAKE_OFF
    cuboids.append(Cuboid((back[0], back[1], clearance + 0.55 * (h - clearance)), yaw, (w * 0.95, 0.05, 0.5), band))
  t = step * 0.05
  for j in scene.intersections:
    if j.signal is None:
      continue
    cuboids += gantry_cuboids(j, j.signal_state(t))
  for start, end, _ in scene.zones:  # an orange gate where a slow zone begins, a blue one where it ends
    cuboids += gate_cuboids(scene.route, start, ZONE_START)
    cuboids += gate_cuboids(scene.route, end, ZONE_END)
  for crosswalk in scene.crosswalks:  # beacons on both kerbs
    for lateral in (road.RIGHT_EDGE - 0.6, road.LEFT_EDGE + 0.6):
      x, y = scene.route.point(crosswalk.s - crosswalk.width / 2 - 0.5, lateral)
      cuboids += [Cuboid((x, y, 1.3), 0.0, (0.2, 0.2, 2.6), (235, 235, 235)),
                  Cuboid((x, y, 2.9), 0.0, (0.7, 0.7, 0.7), BEACON)]
  return cuboids


def gate_cuboids(route: road.Route, s: float, colour: tuple[int, int, int]) -> list[Cuboid]:
  """Two poles and a wide banner across the ego's half of the road at route arc ``s``, facing the ego."""
  heading = float(route.heading_at(s)) + np.pi
  parts = []
  for lateral in (road.RIGHT_EDGE - 0.4, road.CENTRE_LINE):
    x, y = route.point(s, lateral)
    parts.append(Cuboid((x, y, 2.6), heading, (0.25, 0.25, 5.2), (70, 70, 70)))
  x, y = route.point(s, 0.5 * (road.RIGHT_EDGE + road.CENTRE_LINE) - 0.2)
  parts.append(Cuboid((x, y, 4.6), heading, (road.CENTRE_LINE - road.RIGHT_EDGE + 0.4, 0.2, 1.2), colour))
  return parts


def gantry_cuboids(junction: road.Intersection, state: str) -> list[Cuboid]:
  """Pole, beam, LED bar and two signal heads of a junction's gantry (facing the approaching ego)."""
  bx, by, bz = junction.signal_position
  facing = junction.signal_heading  # towards the ego
  along = np.array([np.cos(facing), np.sin(facing)])
  across = np.array([-along[1], along[0]])  # from the ego's view: the ego's right
  span = road.CENTRE_LINE - road.RIGHT_EDGE + 1.0
  pole_xy = np.array([bx, by]) + across * (0.5 * span)
  lit = RED if state == "red" else GREEN
  parts = [Cuboid((pole_xy[0], pole_xy[1], 3.0), facing, (0.3, 0.3, 6.0), (60, 60, 60)),
           Cuboid((bx, by, bz + 0.75), facing, (span, 0.3, 0.3), (60, 60, 60)),
           Cuboid((bx, by, bz), facing, (span - 0.6, 0.25, 1.0), lit)]
  for lane in (-0.5 * road.LANE_WIDTH, 0.5 * road.LANE_WIDTH):
    hx, hy = np.array([bx, by]) + across * lane
    parts.append(Cuboid((hx, hy, bz - 1.6), facing, (1.0, 0.5, 2.2), (25, 25, 25)))
    front = np.array([hx, hy]) + along * 0.28
    parts.append(Cuboid((front[0], front[1], bz - 1.05), facing, (0.8, 0.05, 0.8), RED if state == "red" else DIM))
    parts.append(Cuboid((front[0], front[1], bz - 2.15), facing, (0.8, 0.05, 0.8), GREEN if state != "red" else DIM))
  return parts


_FACES = np.array([[0, 1, 2, 3], [4, 7, 6, 5], [0, 4, 5, 1], [3, 2, 6, 7], [0, 3, 7, 4], [1, 5, 6, 2]])
_NORMALS = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], np.float64)


@dataclasses.dataclass(frozen=True)
class CuboidSet:
  """Cuboids ready to draw from any camera: global corners, face normals and shaded face colours."""

  corners: np.ndarray  # float64 [n, 8, 3]: top face 0-3, bottom 4-7
  normals: np.ndarray  # float64 [n, 6, 3] outward, global
  colours: np.ndarray  # uint8 [n, 6, 3]


_CORNER_SIGNS = np.array([[1, 1, 1], [-1, 1, 1], [-1, -1, 1], [1, -1, 1],
                          [1, 1, -1], [-1, 1, -1], [-1, -1, -1], [1, -1, -1]], np.float64) * 0.5


def prepare_cuboids(cuboids: list[Cuboid]) -> CuboidSet:
  if not cuboids:
    return CuboidSet(np.zeros((0, 8, 3)), np.zeros((0, 6, 3)), np.zeros((0, 6, 3), np.uint8))
  centres = np.array([c.centre for c in cuboids], np.float64)
  sizes = np.array([(c.size[1], c.size[0], c.size[2]) for c in cuboids], np.float64)  # length, width, height
  yaw = np.array([c.yaw for c in cuboids], np.float64)
  cos, sin = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
  local = _CORNER_SIGNS[None] * sizes[:, None]  # [n, 8, 3]
  corners = np.stack([cos * local[..., 0] - sin * local[..., 1] + centres[:, None, 0],
                      sin * local[..., 0] + cos * local[..., 1] + centres[:, None, 1],
                      local[..., 2] + centres[:, None, 2]], axis=-1)
  normals = np.stack([cos * _NORMALS[None, :, 0] - sin * _NORMALS[None, :, 1],
                      sin * _NORMALS[None, :, 0] + cos * _NORMALS[None, :, 1],
                      np.broadcast_to(_NORMALS[None, :, 2], (len(cuboids), 6))], axis=-1)
  base = np.array([c.colour for c in cuboids], np.float64)
  shade = 0.6 + 0.4 * np.clip(normals @ _SUN, 0.0, 1.0)  # [n, 6]
  emissive = base.max(axis=1) >= 250  # lamps emit light: no shading
  shade[emissive] = 1.0
  colours = np.clip(base[:, None] * shade[..., None], 0, 255).astype(np.uint8)
  return CuboidSet(corners, normals, colours)


def _clip_near(poly: np.ndarray) -> np.ndarray:
  """Sutherland-Hodgman clip of a camera-frame polygon [n, 3] to z >= NEAR."""
  inside = poly[:, 2] >= NEAR
  if inside.all():
    return poly
  nxt = np.roll(poly, -1, axis=0)
  crosses = inside != np.roll(inside, -1)
  t = np.where(crosses, (NEAR - poly[:, 2]) / np.where(crosses, nxt[:, 2] - poly[:, 2], 1.0), 0.0)
  hit = poly + t[:, None] * (nxt - poly)
  stacked = np.stack([poly, hit], axis=1)
  return stacked[np.stack([inside, crosses], axis=1)]


def _draw(draw: ImageDraw.ImageDraw, camera: Camera, polys_cam: np.ndarray, colours) -> None:
  """Projects and fills camera-frame polygons [n, k, 3] in order (culling those off-image or behind)."""
  if len(polys_cam) == 0:
    return
  z = polys_cam[..., 2]
  front = z.min(axis=1) >= NEAR
  k = camera.intrinsic
  w, h = camera.width, camera.height
  x, y = polys_cam[..., 0], polys_cam[..., 1]
  # Cull polygons wholly behind the near plane or wholly outside one of the four side planes of the frustum.
  outside = ((z < NEAR).all(1) | (k[0, 0] * x + k[0, 2] * z < 0).all(1) | (-k[0, 0] * x + (w - k[0, 2]) * z < 0).all(1)
             | (k[1, 1] * y + k[1, 2] * z < 0).all(1) | (-k[1, 1] * y + (h - k[1, 2]) * z < 0).all(1))
  visible = ~outside
  with np.errstate(divide="ignore", invalid="ignore"):
    u = k[0, 0] * x / z + k[0, 2]
    v = k[1, 1] * y / z + k[1, 2]
  uv = np.clip(np.stack([u, v], axis=-1), -1e6, 1e6)  # [n, k, 2]
  colour_list = np.asarray(colours).tolist()
  for i in np.flatnonzero(visible).tolist():
    colour = tuple(colour_list[i])
    if front[i]:
      xy = uv[i].ravel().tolist()
    else:
      clipped = _clip_near(polys_cam[i])
      if len(clipped) < 3:
        continue
      xy = np.stack([k[0, 0] * clipped[:, 0] / clipped[:, 2] + k[0, 2],
                     k[1, 1] * clipped[:, 1] / clipped[:, 2] + k[1, 2]], axis=-1).ravel().tolist()
    draw.polygon(xy, fill=colour, outline=colour)


def render(camera: Camera, ego_xy: np.ndarray, ego_yaw: float, ground: tuple[np.ndarray, np.ndarray],
           cuboids: list[Cuboid] | CuboidSet) -> Image.Image:
  """One camera image of the world seen from the ego pose (x, y, yaw on the ground)."""
  image = Image.new("RGB", (camera.width, camera.height), SKY)
  draw = ImageDraw.Draw(image)
  quads, colours = ground
  near = np.linalg.norm(quads[:, 0, :2] - ego_xy, axis=-1) < VIEW_RADIUS
  big = 400.0
  ego_ground = np.array([[big, big, 0.0], [-big, big, 0.0], [-big, -big, 0.0], [big, -big, 0.0]])
  polys = np.concatenate([ego_ground[None], global_to_ego(quads[near], ego_xy, ego_yaw)])
  _draw(draw, camera, camera.ego_to_camera(polys), np.concatenate([np.array([GRASS], np.uint8), colours[near]]))
  cuboids = cuboids if isinstance(cuboids, CuboidSet) else prepare_cuboids(cuboids)
  if len(cuboids.corners) == 0:
    return image
  corners_cam = camera.ego_to_camera(global_to_ego(cuboids.corners, ego_xy, ego_yaw))  # [n, 8, 3]
  depth = np.linalg.norm(corners_cam.mean(axis=1), axis=-1)
  keep = (depth <= VIEW_RADIUS) & (corners_cam[..., 2].max(axis=1) >= NEAR)
  order = np.flatnonzero(keep)[np.argsort(-depth[keep], kind="stable")]  # far to near
  faces = corners_cam[order][:, _FACES]  # [m, 6, 4, 3]
  normals_cam = global_to_ego(cuboids.normals[order], np.zeros(2), ego_yaw) @ camera.rotation_matrix  # rotated only
  facing = np.einsum("mfk,mfk->mf", normals_cam, faces.mean(axis=2)) < 0  # back faces culled
  _draw(draw, camera, faces[facing], cuboids.colours[order][facing])
  return image
