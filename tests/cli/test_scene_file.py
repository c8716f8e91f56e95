"""Scene JSON parsing and validation (shadowfit.scene_file)."""

import copy
import json
import math
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from render.scene import (BoxOccluder, DiskLight, PointLight, PolygonLight, PolygonOccluder, QuadOccluder,
                          RectLight)
from shadowfit.scene_file import Grid, SceneError, load_default_scene, load_scene, scene_from_dict

RECT = {"shape": "rect", "center": [0, 0, 1], "normal": [0, 0, -1], "u_axis": [1, 0, 0],
        "size": [1.0, 0.5], "radiance": 5.0}
DISK = {"shape": "disk", "center": [0.1, 0.2, 1.5], "normal": [0, 0, -1], "radius": 0.25, "radiance": 7.0}
SQUARE_CCW_DOWN = [[0.5, -0.5, 1.0], [-0.5, -0.5, 1.0], [-0.5, 0.5, 1.0], [0.5, 0.5, 1.0]]  # about -z
POLYGON = {"shape": "polygon", "vertices": SQUARE_CCW_DOWN, "radiance": 3.0, "normal": [0, 0, -1]}
POINT = {"shape": "point", "position": [0.3, -0.2, 2.0], "intensity": 12.5}
LIGHTS = {"rect": RECT, "disk": DISK, "polygon": POLYGON, "point": POINT}
DTYPES = [jnp.float32, jnp.float64]
BOX = {"type": "box", "min": [-0.1, -0.1, 0.3], "max": [0.1, 0.1, 0.4]}
ORIENTED_BOX = {"type": "box", "center": [0, 0, 0.35], "normal": [0, 0, 1], "u_axis": [1, 0, 0],
                "size": [0.2, 0.2, 0.1]}
POLYGON_OCCLUDER = {"type": "polygon", "vertices": [[-0.2, -0.1, 0.6], [0.2, -0.1, 0.6], [0.0, 0.2, 0.6]]}
QUAD = {"type": "quad", "center": [0, 0, 0.5], "normal": [0, 0, 1], "u_axis": [1, 0, 0], "size": [0.6, 0.6]}


def _scene(light=RECT, **top):
    """A valid scene dict (fresh copy) with ``light`` and extra top-level keys."""
    return copy.deepcopy({"light": light, "receiver": {"albedo": 0.8}, **top})


def _regular_polygon(count, radius, height, clockwise=False):
    """Regular polygon in the plane z = height, counter-clockwise about -z unless ``clockwise``."""
    angles = -2.0 * math.pi * np.arange(count) / count
    angles = -angles if clockwise else angles
    return [[radius * math.cos(a), radius * math.sin(a), height] for a in angles]


# --- valid scenes ------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("shape", sorted(LIGHTS))
def test_every_light_shape_loads_in_the_requested_dtype(shape, dtype):
    scene, grid = scene_from_dict(_scene(LIGHTS[shape]), dtype)
    assert {"rect": RectLight, "disk": DiskLight, "polygon": PolygonLight, "point": PointLight}[shape] is type(scene.light)
    leaves = jax.tree_util.tree_leaves(scene)
    assert leaves and all(leaf.dtype == dtype for leaf in leaves)
    assert grid == Grid(x_range=(-1.0, 1.0), y_range=(-1.0, 1.0), n=(64, 64))


def test_rect_light_values():
    light = scene_from_dict(_scene(RECT))[0].light
    np.testing.assert_array_equal(light.center, [0, 0, 1])
    np.testing.assert_array_equal(light.normal, [0, 0, -1])
    np.testing.assert_array_equal(light.u_axis, [1, 0, 0])
    np.testing.assert_array_equal(light.size, [1.0, 0.5])
    assert light.radiance.shape == () and float(light.radiance) == 5.0


def test_disk_and_point_light_values():
    disk = scene_from_dict(_scene(DISK))[0].light
    np.testing.assert_array_equal(disk.center, [0.1, 0.2, 1.5])
    assert float(disk.radius) == 0.25 and float(disk.radiance) == 7.0
    point = scene_from_dict(_scene(POINT))[0].light
    np.testing.assert_array_equal(point.position, [0.3, -0.2, 2.0])
    assert float(point.intensity) == 12.5


@pytest.mark.parametrize("with_normal", [True, False])
def test_polygon_light_keeps_vertex_order(with_normal):
    vertices = _regular_polygon(5, 0.3, 1.2)
    light = {"shape": "polygon", "vertices": vertices, "radiance": 2.0}
    if with_normal:
        light["normal"] = [0, 0, -1]
    polygon = scene_from_dict(_scene(light))[0].light
    np.testing.assert_allclose(polygon.vertices, vertices, rtol=0, atol=1e-15)
    assert polygon.vertices.shape == (5, 3) and float(polygon.radiance) == 2.0


def test_tilted_polygon_within_tolerance_loads():
    rotation = np.array([[1, 0, 0], [0, math.cos(0.7), -math.sin(0.7)], [0, math.sin(0.7), math.cos(0.7)]])
    vertices = (np.array(_regular_polygon(6, 0.4, 0.0)) @ rotation.T + [0, 0, 2]).tolist()
    normal = (rotation @ [0, 0, -1]).tolist()
    light = {"shape": "polygon", "vertices": vertices, "radiance": 1.0, "normal": normal}
    assert scene_from_dict(_scene(light))[0].light.vertices.shape == (6, 3)


def test_receiver_defaults_and_patches():
    receiver = scene_from_dict(_scene())[0].receiver
    np.testing.assert_array_equal(receiver.origin, [0, 0, 0])
    np.testing.assert_array_equal(receiver.normal, [0, 0, 1])
    np.testing.assert_array_equal(receiver.u_axis, [1, 0, 0])
    assert float(receiver.albedo) == 0.8
    assert receiver.patch_centers.shape == (0, 2) and receiver.patch_albedos.shape == (0,)
    data = _scene()
    data["receiver"] = {"origin": [0, 0, 0.1], "normal": [0, 1, 0], "u_axis": [0, 0, 1], "albedo": 0.5,
                        "patches": [{"center": [0.1, -0.2], "size": [0.2, 0.3], "albedo": 0.95},
                                    {"center": [0, 0], "size": [0.1, 0.1], "albedo": 0.0}]}
    receiver = scene_from_dict(data)[0].receiver
    np.testing.assert_array_equal(receiver.patch_centers, [[0.1, -0.2], [0, 0]])
    np.testing.assert_array_equal(receiver.patch_sizes, [[0.2, 0.3], [0.1, 0.1]])
    np.testing.assert_array_equal(receiver.patch_albedos, [0.95, 0.0])
    np.testing.assert_array_equal(receiver.v_axis, [1, 0, 0])  # v = n x u


def test_occluders_and_grid_parse():
    data = _scene(
        occluders=[{"type": "quad", "center": [0, 0, 0.5], "normal": [0, 0, 1], "u_axis": [1, 0, 0], "size": [0.6, 0.4]},
                   {"type": "box", "min": [-0.1, -0.1, 0.3], "max": [0.1, 0.1, 0.4]}],
        grid={"x_range": [-1.5, 1.5], "y_range": [-0.5, 2.0], "n": [16, 8]},
        description="test", format_version=1,
    )
    scene, grid = scene_from_dict(data, jnp.float32)
    quad, box = scene.occluders
    assert isinstance(quad, QuadOccluder) and isinstance(box, BoxOccluder)
    np.testing.assert_array_equal(quad.size, np.float32([0.6, 0.4]))
    assert grid == Grid(x_range=(-1.5, 1.5), y_range=(-0.5, 2.0), n=(16, 8))


@pytest.mark.parametrize("dtype", DTYPES)
def test_axis_aligned_box_becomes_an_identity_frame_box(dtype):
    box = scene_from_dict(_scene(occluders=[dict(BOX, min=[-0.1, -0.2, 0.3], max=[0.1, 0.4, 0.4])]), dtype)[0].occluders[0]
    assert isinstance(box, BoxOccluder)
    assert all(leaf.dtype == dtype for leaf in jax.tree_util.tree_leaves(box))
    eps = float(jnp.finfo(dtype).eps)
    np.testing.assert_allclose(box.center, [0.0, 0.1, 0.35], rtol=0, atol=4 * eps)
    np.testing.assert_allclose(box.size, [0.2, 0.6, 0.1], rtol=4 * eps)
    np.testing.assert_array_equal(box.axes, np.eye(3))


@pytest.mark.parametrize("dtype", DTYPES)
def test_oriented_box_axes_are_u_v_n(dtype):
    data = _scene(occluders=[dict(ORIENTED_BOX, center=[0.2, -0.1, 0.5], normal=[0, 1, 0], u_axis=[1, 0, 0],
                                  size=[0.3, 0.2, 0.1])])
    box = scene_from_dict(data, dtype)[0].occluders[0]
    assert isinstance(box, BoxOccluder)
    assert all(leaf.dtype == dtype for leaf in jax.tree_util.tree_leaves(box))
    np.testing.assert_array_equal(box.center, np.array([0.2, -0.1, 0.5], dtype))
    np.testing.assert_array_equal(box.axes, [[1, 0, 0], [0, 0, -1], [0, 1, 0]])  # u, v = n x u, n
    np.testing.assert_array_equal(box.size, np.array([0.3, 0.2, 0.1], dtype))


def test_tilted_oriented_box_axes_are_orthonormal_and_right_handed():
    normal = [0.0, -0.6, 0.8000004]  # unit within 1e-6: normalised
    u_axis = [1.0, 3e-7, 0.0]  # orthogonal within 1e-6: orthonormalised
    box = scene_from_dict(_scene(occluders=[dict(ORIENTED_BOX, normal=normal, u_axis=u_axis)]))[0].occluders[0]
    axes = np.asarray(box.axes)
    np.testing.assert_allclose(axes @ axes.T, np.eye(3), rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.cross(axes[0], axes[1]), axes[2], rtol=0, atol=1e-15)
    np.testing.assert_allclose(axes[2], [0, -0.6, 0.8], rtol=0, atol=1e-6)
    np.testing.assert_allclose(axes[0], [1, 0, 0], rtol=0, atol=1e-6)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("clockwise", [False, True])
def test_polygon_occluder_of_either_orientation_keeps_its_vertices(clockwise, dtype):
    vertices = _regular_polygon(6, 0.25, 0.5, clockwise=clockwise)
    occluder = scene_from_dict(_scene(occluders=[{"type": "polygon", "vertices": vertices}]), dtype)[0].occluders[0]
    assert isinstance(occluder, PolygonOccluder)
    assert occluder.vertices.dtype == dtype and occluder.vertices.shape == (6, 3)
    np.testing.assert_array_equal(occluder.vertices, np.array(vertices, dtype))


def test_polygon_occluder_within_planarity_tolerance_loads():
    vertices = np.array(_regular_polygon(5, 1.0, 0.5))
    vertices[2, 2] += 0.5e-9  # well inside 1e-9 x size of the best-fit plane
    occluder = scene_from_dict(_scene(occluders=[{"type": "polygon", "vertices": vertices.tolist()}]))[0].occluders[0]
    np.testing.assert_array_equal(occluder.vertices, vertices)


def test_non_planar_polygon_occluder_names_the_farthest_vertex_and_its_distance():
    vertices = np.array(_regular_polygon(5, 0.5, 0.3))
    vertices[1, 2] += 0.01
    relative = vertices - vertices.mean(axis=0)
    plane_normal = np.linalg.svd(relative)[2][-1]  # least-squares plane through the centroid
    distance = np.abs(relative @ plane_normal)  # m
    k = int(np.argmax(distance))
    with pytest.raises(SceneError) as caught:
        scene_from_dict(_scene(occluders=[QUAD, {"type": "polygon", "vertices": vertices.tolist()}]))
    message = str(caught.value)
    assert "\n" not in message
    assert message.startswith("occluders[1].vertices must be planar (distance from the best-fit plane <= 1e-9 x size")
    assert message.endswith(f"got occluders[1].vertices[{k}] at {distance[k]:.3g} m")


@pytest.mark.parametrize(("first", "second"), [("min", "center"), ("center", "max"), ("size", "min")])
def test_mixed_box_forms_name_the_second_form_key(first, second):
    values = {**BOX, **ORIENTED_BOX}
    occluder = {"type": "box", first: values[first], second: values[second]}
    message = (f"occluders[0].{second} cannot be combined with occluders[0].{first} (a box is given by either "
               f"min and max, or center, normal, u_axis and size), got ")
    with pytest.raises(SceneError, match=re.escape(message)) as caught:
        scene_from_dict(_scene(occluders=[occluder]))
    assert "\n" not in str(caught.value)


def test_normals_within_tolerance_are_normalised():
    light = dict(RECT, normal=[0, 0, -1.0000004], u_axis=[1, 0, 4e-7])
    light = scene_from_dict(_scene(light))[0].light
    assert abs(float(jnp.linalg.norm(light.normal)) - 1.0) < 1e-15
    assert abs(float(light.u_axis @ light.normal)) < 1e-15


def test_grid_points_convention_on_a_tilted_offset_receiver():
    data = _scene()
    data["receiver"] = {"origin": [1.0, 2.0, 3.0], "normal": [0, -0.6, 0.8], "u_axis": [1, 0, 0], "albedo": 0.5}
    scene, _ = scene_from_dict(data)
    grid = Grid(x_range=(-1.0, 2.0), y_range=(0.5, 1.5), n=(6, 4))
    points = np.asarray(grid.points(scene.receiver))
    assert points.shape == (4, 6, 3)
    u, v = np.array([1.0, 0, 0]), np.cross([0, -0.6, 0.8], [1.0, 0, 0])
    for j in range(4):
        for i in range(6):
            s, t = -1.0 + (i + 0.5) * 3.0 / 6, 0.5 + (j + 0.5) * 1.0 / 4
            np.testing.assert_allclose(points[j, i], [1.0, 2.0, 3.0] + s * u + t * v, rtol=0, atol=1e-15)
    x, y = grid.coordinates()
    np.testing.assert_allclose(x, [-0.75, -0.25, 0.25, 0.75, 1.25, 1.75])
    np.testing.assert_allclose(y, [0.625, 0.875, 1.125, 1.375])


def test_grid_points_follow_receiver_dtype():
    scene, grid = scene_from_dict(_scene(grid={"n": [3, 2]}), jnp.float32)
    assert grid.points(scene.receiver).dtype == jnp.float32
    assert grid.points(scene.receiver).shape == (2, 3, 3)


def test_load_scene_reads_a_file(tmp_path):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(_scene(DISK, grid={"n": [4, 5]})))
    scene, grid = load_scene(path, jnp.float32)
    assert isinstance(scene.light, DiskLight) and scene.light.radius.dtype == jnp.float32
    assert grid.n == (4, 5)


def test_default_scene():
    scene, grid = load_default_scene()
    assert isinstance(scene.light, RectLight) and scene.occluders == ()
    np.testing.assert_array_equal(scene.light.center, [0, 0, 1])
    np.testing.assert_array_equal(scene.light.normal, [0, 0, -1])
    np.testing.assert_array_equal(scene.light.size, [0.5, 0.5])
    assert float(scene.light.radiance) == 100.0 and float(scene.receiver.albedo) == 0.8
    np.testing.assert_array_equal(scene.receiver.patch_sizes, [[0.2, 0.2]])
    np.testing.assert_array_equal(scene.receiver.patch_albedos, [0.95])
    assert grid == Grid(x_range=(-1.5, 1.5), y_range=(-1.5, 1.5), n=(128, 128))


# --- bad input -----------------------------------------------------------------------


def _light(**changes):
    """RECT with keys replaced; a value of None removes the key."""
    light = dict(RECT, **changes)
    return _scene({k: v for k, v in light.items() if v is not None})


def _polygon(vertices, **changes):
    return _scene(dict({"shape": "polygon", "vertices": vertices, "radiance": 1.0}, **changes))


def _occluder(base=POLYGON_OCCLUDER, **changes):
    """A scene whose occluders are QUAD and ``base`` with keys replaced (None removes a key)."""
    occluder = {k: v for k, v in dict(base, **changes).items() if v is not None}
    return _scene(occluders=[QUAD, occluder])


def _receiver(**changes):
    data = _scene()
    data["receiver"].update(changes)
    return data


NAN, INF = float("nan"), float("inf")

BAD_SCENES = {
    # structure and unknown keys
    "root not an object": ([], "scene must be a JSON object, got []"),
    "unknown top-level key": (_scene(lights=[]), 'scene: unknown key "lights"; allowed keys: description, '
                              "format_version, grid, light, occluders, receiver"),
    "unknown light key": (_light(colour="red"), 'light: unknown key "colour"; allowed keys: center, normal, '
                          "radiance, shape, size, u_axis"),
    "unknown receiver key": (_receiver(albdo=0.5), 'receiver: unknown key "albdo"'),
    "unknown patch key": (_receiver(patches=[{"center": [0, 0], "size": [1, 1], "albedo": 1, "x": 1}]),
                          'receiver.patches[0]: unknown key "x"'),
    "unknown occluder key": (_scene(occluders=[dict(BOX, colour=1)]), 'occluders[0]: unknown key "colour"'),
    "unknown grid key": (_scene(grid={"nx": 3}), 'grid: unknown key "nx"; allowed keys: n, x_range, y_range'),
    "missing light": ({"receiver": {"albedo": 0.5}}, "scene.light is required"),
    "missing radiance": (_light(radiance=None), "light.radiance is required"),
    "missing albedo": (_scene() | {"receiver": {}}, "receiver.albedo is required"),
    "missing shape": (_light(shape=None), "light.shape is required"),
    "unknown shape": (_light(shape="sphere"), 'light.shape must be one of rect, disk, polygon, point, got "sphere"'),
    "shape not a string": (_light(shape=["rect"]), 'light.shape must be one of rect, disk, polygon, point, got ["rect"]'),
    "bad description": (_scene(description=5), "description must be a string, got 5"),
    "bad format_version": (_scene(format_version=2), "format_version must be 1, got 2"),
    # types and shapes
    "center is a string": (_light(center="abc"), 'light.center must be a list of 3 numbers in m, got "abc"'),
    "center too short": (_light(center=[0, 1]), "light.center must be a list of 3 numbers in m, got [0, 1]"),
    "radiance is a string": (_light(radiance="5"), 'light.radiance must be a number in W/(m^2 sr), got "5"'),
    "radiance is a bool": (_light(radiance=True), "light.radiance must be a number in W/(m^2 sr), got True"),
    "occluders not a list": (_scene(occluders={}), "occluders must be a list, got {}"),
    # non-finite values
    "NaN radiance": (_light(radiance=NAN), "light.radiance must be finite in W/(m^2 sr), got nan"),
    "inf center": (_light(center=[0, INF, 1]), "light.center[1] must be finite in m, got inf"),
    "NaN grid range": (_scene(grid={"x_range": [NAN, 1]}), "grid.x_range[0] must be finite in m, got nan"),
    # directions
    "normal not unit": (_light(normal=[0, 0, -2]),
                        "light.normal must be a unit vector (|n| = 1 within 1e-6), got [0, 0, -2] (|n| = 2)"),
    "zero normal": (_light(normal=[0, 0, 0]), "light.normal must be a unit vector (|n| = 1 within 1e-6), "
                    "got [0, 0, 0] (|n| = 0)"),
    "u_axis not unit": (_light(u_axis=[2, 0, 0]), "light.u_axis must be a unit vector"),
    "u_axis not orthogonal": (_light(u_axis=[0.6, 0, 0.8]), "light.u_axis must be orthogonal to light.normal "
                              "(|u.n| <= 1e-6), got [0.6, 0, 0.8] (u.n = -0.8)"),
    "receiver default u_axis not orthogonal": (_receiver(normal=[1, 0, 0]),
                                               "receiver.u_axis (default [1, 0, 0]) must be orthogonal to receiver.normal"),
    # sizes and magnitudes
    "negative size": (_light(size=[-0.01, 1.0]), "light.size[0] must be > 0 m, got -0.01"),
    "zero size": (_light(size=[1.0, 0]), "light.size[1] must be > 0 m, got 0"),
    "zero radius": (_scene(dict(DISK, radius=0)), "light.radius must be > 0 m, got 0"),
    "negative radiance": (_light(radiance=-1.0), "light.radiance must be >= 0 W/(m^2 sr), got -1.0"),
    "negative intensity": (_scene(dict(POINT, intensity=-2)), "light.intensity must be >= 0 W/sr, got -2"),
    "albedo above 1": (_receiver(albedo=1.2), "receiver.albedo must be in [0, 1], got 1.2"),
    "albedo below 0": (_receiver(albedo=-0.1), "receiver.albedo must be in [0, 1], got -0.1"),
    "patch albedo": (_receiver(patches=[{"center": [0, 0], "size": [1, 1], "albedo": 1.5}]),
                     "receiver.patches[0].albedo must be in [0, 1], got 1.5"),
    "patch size": (_receiver(patches=[{"center": [0, 0], "size": [1, -1], "albedo": 1}]),
                   "receiver.patches[0].size[1] must be > 0 m, got -1"),
    # polygons
    "two vertices": (_polygon(SQUARE_CCW_DOWN[:2]), "light.vertices must have at least 3 vertices, got 2"),
    "vertex not a 3-vector": (_polygon([[0, 0, 1], [1, 0, 1], [1, 1]]),
                              "light.vertices[2] must be a list of 3 numbers in m, got [1, 1]"),
    "repeated vertex": (_polygon([[0, 0, 1], [1, 0, 1], [1, 0, 1], [0, 1, 1]]), r"light.vertices[2] repeats light.vertices[1]"),
    "collinear vertex": (_polygon([[0, 0, 1], [0.5, 0, 1], [1, 0, 1], [0, 1, 1]]),
                         "light.vertices[1] is collinear with its neighbours"),
    "non-planar": (_polygon([[0, 0, 1], [1, 0, 1], [1, 1, 1.01], [0, 1, 1]]), "light.vertices must be planar"),
    "non-convex": (_polygon([[0, 0, 1], [2, 0, 1], [1, 0.5, 1], [2, 2, 1], [0, 2, 1]]),
                   "light.vertices must form a convex polygon, got a reflex turn at light.vertices[2]"),
    "bow tie": (_polygon([[0, 0, 1], [1, 1, 1], [1, 0, 1], [0, 1, 1]]), "light.vertices enclose no area"),
    "pentagram": (_polygon([_regular_polygon(5, 1.0, 1.0)[k] for k in (0, 2, 4, 1, 3)]),
                  "light.vertices must form a simple polygon, got a vertex order that winds 2 times"),
    "clockwise about the normal": (_polygon(_regular_polygon(5, 0.3, 1.0, clockwise=True), normal=[0, 0, -1]),
                                   "light.vertices must be counter-clockwise about light.normal, got clockwise"),
    "normal off the plane": (_polygon(SQUARE_CCW_DOWN, normal=[0, 0.6, -0.8]),
                             "light.normal must be perpendicular to the polygon"),
    # occluders
    "unknown occluder type": (_scene(occluders=[{"type": "sphere"}]),
                              'occluders[0].type must be one of quad, polygon, box, got "sphere"'),
    "occluder type not a string": (_scene(occluders=[{"type": ["box"]}]),
                                   'occluders[0].type must be one of quad, polygon, box, got ["box"]'),
    "missing occluder type": (_scene(occluders=[{"min": [0, 0, 0]}]),
                              "occluders[0].type is required; one of quad, polygon, box"),
    "polygon occluder two vertices": (_occluder(vertices=[[0, 0, 1], [1, 0, 1]]),
                                      "occluders[1].vertices must have at least 3 vertices, got 2"),
    "polygon occluder vertex not finite": (_occluder(vertices=[[0, 0, 1], [1, 0, 1], [1, NAN, 1]]),
                                           "occluders[1].vertices[2][1] must be finite in m, got nan"),
    "polygon occluder repeated vertex": (_occluder(vertices=[[0, 0, 1], [1, 0, 1], [1, 0, 1], [0, 1, 1]]),
                                         "occluders[1].vertices[2] repeats occluders[1].vertices[1], "
                                         "got [1.0, 0.0, 1.0] m"),
    "polygon occluder collinear vertex": (_occluder(vertices=[[0, 0, 1], [0.5, 0, 1], [1, 0, 1], [0, 1, 1]]),
                                          "occluders[1].vertices[1] is collinear with its neighbours "
                                          "(degenerate polygon), got [0.5, 0.0, 1.0] m"),
    "polygon occluder non-planar": (_occluder(vertices=[[0, 0, 1], [1, 0, 1], [1, 1, 1.01], [0, 1, 1]]),
                                    "occluders[1].vertices must be planar (distance from the best-fit plane "
                                    "<= 1e-9 x size = 7.07e-10 m), got occluders[1].vertices["),
    "polygon occluder non-convex": (_occluder(vertices=[[0, 0, 1], [2, 0, 1], [1, 0.5, 1], [2, 2, 1], [0, 2, 1]]),
                                    "occluders[1].vertices must form a convex polygon, got a reflex turn at "
                                    "occluders[1].vertices[2] = [1.0, 0.5, 1.0] m"),
    "polygon occluder non-convex clockwise": (_occluder(vertices=[[0, 2, 1], [2, 2, 1], [1, 1.5, 1], [2, 0, 1],
                                                                  [0, 0, 1]]),  # the case above mirrored
                                              "occluders[1].vertices must form a convex polygon, got a reflex turn "
                                              "at occluders[1].vertices[2] = [1.0, 1.5, 1.0] m"),
    "polygon occluder bow tie": (_occluder(vertices=[[0, 0, 1], [1, 1, 1], [1, 0, 1], [0, 1, 1]]),
                                 "occluders[1].vertices enclose no area (self-intersecting polygon), got area 0 m^2"),
    "polygon occluder pentagram": (_occluder(vertices=[_regular_polygon(5, 1.0, 1.0)[k] for k in (0, 2, 4, 1, 3)]),
                                   "occluders[1].vertices must form a simple polygon, got a vertex order that "
                                   "winds 2 times"),
    "polygon occluder with a normal": (_occluder(normal=[0, 0, 1]), 'occluders[1]: unknown key "normal"'),
    "oriented box zero size": (_occluder(ORIENTED_BOX, size=[0.2, 0, 0.1]), "occluders[1].size[1] must be > 0 m, got 0"),
    "oriented box negative size": (_occluder(ORIENTED_BOX, size=[0.2, 0.2, -0.1]),
                                   "occluders[1].size[2] must be > 0 m, got -0.1"),
    "oriented box size of 2": (_occluder(ORIENTED_BOX, size=[0.2, 0.2]),
                               "occluders[1].size must be a list of 3 numbers in m, got [0.2, 0.2]"),
    "oriented box normal not unit": (_occluder(ORIENTED_BOX, normal=[0, 0, 1.01]),
                                     "occluders[1].normal must be a unit vector (|n| = 1 within 1e-6), "
                                     "got [0, 0, 1.01] (|n| = 1.01)"),
    "oriented box u_axis not orthogonal": (_occluder(ORIENTED_BOX, u_axis=[0.8, 0, 0.6]),
                                           "occluders[1].u_axis must be orthogonal to occluders[1].normal "
                                           "(|u.n| <= 1e-6), got [0.8, 0, 0.6] (u.n = 0.6)"),
    "oriented box missing u_axis": (_occluder(ORIENTED_BOX, u_axis=None), "occluders[1].u_axis is required"),
    "box min with center": (_occluder(BOX, center=[0, 0, 0.35]),
                            "occluders[1].center cannot be combined with occluders[1].min (a box is given by either "
                            "min and max, or center, normal, u_axis and size), got [0, 0, 0.35]"),
    "box center with max": (_occluder(ORIENTED_BOX, max=[1, 1, 1]),
                            "occluders[1].max cannot be combined with occluders[1].center (a box is given by either "
                            "min and max, or center, normal, u_axis and size), got [1, 1, 1]"),
    "box without either form": (_scene(occluders=[{"type": "box"}]),
                                "occluders[0] (box) needs either min and max, or center, normal, u_axis and size"),
    "box max only": (_occluder(BOX, min=None), "occluders[1].min is required"),
    "quad size": (_scene(occluders=[dict(QUAD, size=[0.6, -0.2])]), "occluders[0].size[1] must be > 0 m, got -0.2"),
    "quad normal": (_scene(occluders=[dict(QUAD, normal=[0, 0, 0.5])]), "occluders[0].normal must be a unit vector"),
    "box min > max": (_occluder(BOX, min=[-0.1, -0.1, 0.5]),
                      "occluders[1].min[2] must be < occluders[1].max[2] = 0.4 m, got 0.5"),
    "box min == max": (_occluder(BOX, min=[0.1, -0.1, 0.3]),
                       "occluders[1].min[0] must be < occluders[1].max[0] = 0.1 m, got 0.1"),
    # grid
    "grid n zero": (_scene(grid={"n": [0, 4]}), "grid.n[0] must be a positive integer, got 0"),
    "grid n fractional": (_scene(grid={"n": [4, 4.5]}), "grid.n[1] must be a positive integer, got 4.5"),
    "grid n bool": (_scene(grid={"n": [True, 4]}), "grid.n[0] must be a positive integer, got True"),
    "grid n shape": (_scene(grid={"n": [4]}), "grid.n must be a list of 2 integers, got [4]"),
    "grid range decreasing": (_scene(grid={"y_range": [1, -1]}),
                              "grid.y_range must be increasing (y0 < y1) in m, got [1, -1]"),
}


@pytest.mark.parametrize("case", sorted(BAD_SCENES))
def test_bad_scene_raises_scene_error_naming_field_and_value(case):
    data, message = BAD_SCENES[case]
    with pytest.raises(SceneError, match=re.escape(message)) as caught:
        scene_from_dict(data)
    assert "\n" not in str(caught.value)


@pytest.mark.parametrize(
    ("literal", "message"),
    [("NaN", "light.radiance must be finite in W/(m^2 sr), got nan"),
     ("Infinity", "light.radiance must be finite in W/(m^2 sr), got inf"),
     ("1e400", "light.radiance must be finite in W/(m^2 sr), got inf")],
)
def test_non_finite_json_literals_are_rejected(tmp_path, literal, message):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(_scene()).replace('"radiance": 5.0', f'"radiance": {literal}'))
    with pytest.raises(SceneError, match=re.escape(f"{path}: {message}")):
        load_scene(path)


def test_malformed_json_reports_line_and_column(tmp_path):
    path = tmp_path / "scene.json"
    path.write_text('{\n  "light": {"shape": "rect",\n  "receiver" {}\n}\n')
    with pytest.raises(SceneError, match=re.escape(f"{path}: invalid JSON at line 3, column 14: Expecting ':' delimiter")):
        load_scene(path)


def test_missing_file(tmp_path):
    with pytest.raises(SceneError, match="scene file not found: .*nope.json"):
        load_scene(tmp_path / "nope.json")


def test_bad_dtype_is_a_value_error():
    with pytest.raises(ValueError, match="dtype must be a floating dtype, got int32"):
        scene_from_dict(_scene(), jnp.int32)
    with jax.enable_x64(False), pytest.raises(ValueError, match="float64 needs jax_enable_x64"):
        scene_from_dict(_scene(), jnp.float64)


def test_duplicate_json_keys_are_rejected(tmp_path):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(_scene()).replace('"radiance": 5.0', '"radiance": 5.0, "radiance": 6.0'))
    with pytest.raises(SceneError, match=re.escape(f'{path}: duplicate key "radiance" in a JSON object')):
        load_scene(path)


def test_the_example_in_docs_scene_md_loads():
    text = (Path(__file__).resolve().parents[2] / "docs" / "scene.md").read_text()
    example = re.search(r"```json\n(.*?)```", text, re.S).group(1)
    scene, grid = scene_from_dict(json.loads(example))
    assert isinstance(scene.light, RectLight)
    assert [type(o) for o in scene.occluders] == [QuadOccluder, PolygonOccluder, BoxOccluder, BoxOccluder]
    assert grid.n == (64, 64)


def test_polygon_checks_are_scale_free():
    pentagon = np.array(_regular_polygon(5, 1.0, 0.0))
    for scale, offset in [(1e-6, [0, 0, 1e-6]), (1e4, [3e4, -2e4, 1e5])]:
        light = {"shape": "polygon", "vertices": (pentagon * scale + offset).tolist(), "radiance": 1.0,
                 "normal": [0, 0, -1]}
        assert scene_from_dict(_scene(light))[0].light.vertices.shape == (5, 3)
        dented = pentagon.copy()
        dented[2] *= 0.2  # pull one vertex towards the centre: reflex
        light["vertices"] = (dented * scale + offset).tolist()
        with pytest.raises(SceneError, match=re.escape("got a reflex turn at light.vertices[2]")):
            scene_from_dict(_scene(light))


FUZZ_VALUES = [[], {}, "x", None, True, float("nan"), -1, [1, 2, 3, 4], [[1]], 1e300]
FULL_SCENE = _scene(
    dict(POLYGON, vertices=_regular_polygon(5, 0.3, 1.0)),
    receiver={"origin": [0, 0, 0], "normal": [0, 0, 1], "u_axis": [1, 0, 0], "albedo": 0.8,
              "patches": [{"center": [0, 0], "size": [0.2, 0.2], "albedo": 0.9}]},
    occluders=[dict(QUAD), dict(BOX), dict(ORIENTED_BOX), dict(POLYGON_OCCLUDER)], grid={"x_range": [-1, 1], "y_range": [-1, 1], "n": [4, 4]},
    description="all keys", format_version=1,
)


def _leaf_paths(value, path=()):
    if isinstance(value, dict):
        for key, item in value.items():
            yield path + (key,)
            yield from _leaf_paths(item, path + (key,))
    elif isinstance(value, list):
        for k, item in enumerate(value):
            yield path + (k,)
            yield from _leaf_paths(item, path + (k,))


@pytest.mark.parametrize("light", [FULL_SCENE["light"], RECT, DISK, POINT], ids=["polygon", "rect", "disk", "point"])
def test_garbage_anywhere_is_a_scene_error_or_accepted(light):
    """Replacing any value by junk never raises anything but a one-line SceneError."""
    base = dict(copy.deepcopy(FULL_SCENE), light=copy.deepcopy(light))
    scene_from_dict(base)
    for path in _leaf_paths(base):
        for junk in FUZZ_VALUES:
            data = copy.deepcopy(base)
            parent = data
            for key in path[:-1]:
                parent = parent[key]
            parent[path[-1]] = junk
            try:
                scene_from_dict(data)
            except SceneError as error:
                assert "\n" not in str(error)
