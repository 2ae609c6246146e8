"""Render one scene of the held-out evaluation set with Blender Cycles on the CPU.

The scene is built procedurally from its kind and a seed (Blender's own
procedural textures, principled materials, area/sun lights, a world colour
or sky), rendered from a hand-held-like camera path, and written as an MVSNet
folder, a COLMAP text sparse model of the same cameras and a GT point cloud
(docs/heldout.md has the layout; /work/shared/docs/formats.md the formats).

Runs inside Blender (Debian: `apt-get install -y blender`, 3.4.1):

    blender -b --factory-startup -noaudio --python-exit-code 1 \
        --python scripts/heldout/render_scene.py -- --scene table --seed 1 --out data/heldout/table

Depth comes from Cycles' Depth pass, which is planar z-depth along the
camera's optical axis and is not averaged over samples (checked against ray
casts: docs/heldout.md). It is rendered in a pass of its own with one sample
and a 0.01-pixel filter, so each value is the depth at the pixel centre
whatever point of the pixel the colour render samples first.
"""

import argparse
import json
import math
import os
import random
import shutil
import struct
import sys
import time
from array import array

try:
    import bmesh
    import bpy
    from mathutils import Matrix
except ImportError:
    sys.exit(
        "render_scene.py runs inside Blender:\n"
        "  blender -b --factory-startup -noaudio --python-exit-code 1 "
        "--python render_scene.py -- --scene table --out DIR\n"
        "(install Blender with `apt-get install -y blender`)"
    )

# Neighbours listed per view in pair.txt (MVSNet's converter keeps 10).
PAIR_NEIGHBOURS = 10
# View selection prior (colmap2mvsnet, nodes/src/io/view_select.rs): a
# Gaussian in the triangulation angle, peak 5 deg, sigma 1 deg below, 10 above.
PRIOR_PEAK_DEG = 5.0
PRIOR_SIGMA_BELOW_DEG = 1.0
PRIOR_SIGMA_ABOVE_DEG = 10.0
# A 3D point is visible in a view when that view's GT depth at its projection
# agrees with the point's depth within this relative tolerance.
VISIBILITY_TOLERANCE = 0.005
# Pixel stride of the GT depth samples behind the sparse model (per view,
# with a per-view random offset) and behind gt.ply.
SPARSE_STRIDE = 12
CLOUD_STRIDE = 2
# gt.ply keeps one point per voxel of this many times the scene's median
# depth: a quarter of the evaluation threshold tau = 1 % of the median depth.
CLOUD_VOXEL_OF_MEDIAN_DEPTH = 0.0025
# The depth range in cam.txt covers every GT depth of the view with this
# margin (relative), sampled by DEPTH_NUM planes.
DEPTH_MARGIN = 0.05
DEPTH_NUM = 192
# Cycles writes 1e10 into the Depth pass where the ray hits nothing; a
# depth at or beyond this is sky.
SKY_DEPTH = 1e9


# --------------------------------------------------------------------------
# Small linear algebra in double precision (mathutils is float32).


def mat3_mul_vec(m, v):
    return (
        m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
        m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
        m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2],
    )


def transpose3(m):
    return [[m[j][i] for j in range(3)] for i in range(3)]


def sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


def scale(a, s):
    return (a[0] * s, a[1] * s, a[2] * s)


def dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def cross(a, b):
    return (
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    )


def normalized(a):
    n = math.sqrt(dot(a, a))
    return (a[0] / n, a[1] / n, a[2] / n)


def quaternion_from_rotation(r):
    """Hamilton quaternion (w, x, y, z) of a rotation matrix (Shepperd)."""
    trace = r[0][0] + r[1][1] + r[2][2]
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = (0.25 * s, (r[2][1] - r[1][2]) / s, (r[0][2] - r[2][0]) / s, (r[1][0] - r[0][1]) / s)
    elif r[0][0] > r[1][1] and r[0][0] > r[2][2]:
        s = 2.0 * math.sqrt(1.0 + r[0][0] - r[1][1] - r[2][2])
        q = ((r[2][1] - r[1][2]) / s, 0.25 * s, (r[0][1] + r[1][0]) / s, (r[0][2] + r[2][0]) / s)
    elif r[1][1] > r[2][2]:
        s = 2.0 * math.sqrt(1.0 + r[1][1] - r[0][0] - r[2][2])
        q = ((r[0][2] - r[2][0]) / s, (r[0][1] + r[1][0]) / s, 0.25 * s, (r[1][2] + r[2][1]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + r[2][2] - r[0][0] - r[1][1])
        q = ((r[1][0] - r[0][1]) / s, (r[0][2] + r[2][0]) / s, (r[1][2] + r[2][1]) / s, 0.25 * s)
    # COLMAP writes w >= 0; both signs are the same rotation.
    return q if q[0] >= 0.0 else tuple(-x for x in q)


class Camera:
    """A pinhole camera in the OpenCV convention (x right, y down, z
    forward), pixel centres at integer coordinates (MVSNet, formats.md)."""

    def __init__(self, blender_world_from_cam, focal_px, width, height):
        # Blender's camera looks down -Z with +Y up: flip y and z.
        m = blender_world_from_cam
        world_from_cam = [[m[i][0], -m[i][1], -m[i][2]] for i in range(3)]
        self.center = (m[0][3], m[1][3], m[2][3])
        self.cam_from_world_rot = transpose3(world_from_cam)
        self.world_from_cam_rot = world_from_cam
        self.translation = scale(mat3_mul_vec(self.cam_from_world_rot, self.center), -1.0)
        self.focal = focal_px
        self.width = width
        self.height = height
        # Cycles samples pixel (col, row) at (col + 0.5, row + 0.5) of a
        # raster whose top-left corner is (0, 0): with integer pixel centres
        # the principal point of an unshifted camera is (W/2 - 0.5, H/2 - 0.5).
        self.cx = width / 2.0 - 0.5
        self.cy = height / 2.0 - 0.5

    def point_in_cam(self, p):
        return add(mat3_mul_vec(self.cam_from_world_rot, p), self.translation)

    def backproject(self, col, row, depth):
        x = (col - self.cx) / self.focal * depth
        y = (row - self.cy) / self.focal * depth
        return add(mat3_mul_vec(self.world_from_cam_rot, (x, y, depth)), self.center)

    def project(self, p):
        """(col, row, depth) of a world point; depth <= 0 behind the camera."""
        x, y, z = self.point_in_cam(p)
        if z <= 0.0:
            return (0.0, 0.0, z)
        return (self.focal * x / z + self.cx, self.focal * y / z + self.cy, z)


def sample_depth(depth, width, height, col, row):
    """GT depth at a sub-pixel position: bilinear where the four pixels around
    it are valid and agree within 1 % (one surface), else the nearest pixel;
    0 outside the image or on sky."""
    if not (-0.5 <= col < width - 0.5 and -0.5 <= row < height - 0.5):
        return 0.0
    c0 = min(max(int(math.floor(col)), 0), width - 2)
    r0 = min(max(int(math.floor(row)), 0), height - 2)
    fc = min(max(col - c0, 0.0), 1.0)
    fr = min(max(row - r0, 0.0), 1.0)
    i = r0 * width + c0
    d00, d01, d10, d11 = depth[i], depth[i + 1], depth[i + width], depth[i + width + 1]
    lo = min(d00, d01, d10, d11)
    if lo > 0.0 and max(d00, d01, d10, d11) < lo * 1.01:
        top = d00 + (d01 - d00) * fc
        bottom = d10 + (d11 - d10) * fc
        return top + (bottom - top) * fr
    nc = min(max(int(round(col)), 0), width - 1)
    nr = min(max(int(round(row)), 0), height - 1)
    return depth[nr * width + nc]


def visible_in(camera, depth, p):
    """Whether world point `p` is on the surface `camera`'s GT depth shows."""
    col, row, z = camera.project(p)
    if z <= 0.0:
        return False
    d = sample_depth(depth, camera.width, camera.height, col, row)
    return d > 0.0 and abs(d - z) <= VISIBILITY_TOLERANCE * z


def triangulation_weight(angle_deg):
    sigma = PRIOR_SIGMA_BELOW_DEG if angle_deg <= PRIOR_PEAK_DEG else PRIOR_SIGMA_ABOVE_DEG
    return math.exp(-((angle_deg - PRIOR_PEAK_DEG) ** 2) / (2.0 * sigma * sigma))


# --------------------------------------------------------------------------
# Scene building: meshes, materials, lights.


class Builder:
    """Adds meshes, materials and lights to the scene; `rng` is the only
    source of randomness, so a seed fixes the scene."""

    def __init__(self, rng):
        self.rng = rng
        self.count = 0

    def _name(self, stem):
        self.count += 1
        return f"{stem}.{self.count:03d}"

    # Meshes -----------------------------------------------------------

    def mesh(self, stem, verts, faces, material, location=(0, 0, 0), rotation=(0, 0, 0),
             smooth=False, subdivide=0):
        me = bpy.data.meshes.new(self._name(stem))
        me.from_pydata(verts, [], faces)
        me.validate()
        me.update()
        if smooth:
            me.polygons.foreach_set("use_smooth", [True] * len(me.polygons))
            # Keep sharp edges (cylinder rims, box corners) sharp.
            me.use_auto_smooth = True
            me.auto_smooth_angle = math.radians(40.0)
        me.materials.append(material)
        ob = bpy.data.objects.new(me.name, me)
        ob.location = location
        ob.rotation_euler = rotation
        if subdivide:
            mod = ob.modifiers.new("subdivision", "SUBSURF")
            mod.levels = subdivide
            mod.render_levels = subdivide
        bpy.context.scene.collection.objects.link(ob)
        return ob

    def box(self, size, location, material, rotation=(0, 0, 0)):
        """An axis-aligned box of `size` centred on `location` (metres)."""
        sx, sy, sz = (s / 2.0 for s in size)
        verts = [(x, y, z) for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)]
        faces = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
        return self.mesh("box", verts, faces, material, location, rotation)

    def lathe(self, profile, material, location, segments=48, closed=False, rotation=(0, 0, 0),
              subdivide=0):
        """A surface of revolution about z of `profile` [(radius, z), ...];
        a radius of 0 at an end is a pole. `closed` joins the last profile
        point to the first (a torus)."""
        verts, rings = [], []
        for r, z in profile:
            if r == 0.0:
                rings.append([len(verts)])
                verts.append((0.0, 0.0, z))
            else:
                ring = []
                for k in range(segments):
                    a = 2.0 * math.pi * k / segments
                    ring.append(len(verts))
                    verts.append((r * math.cos(a), r * math.sin(a), z))
                rings.append(ring)
        pairs = list(zip(rings, rings[1:]))
        if closed:
            pairs.append((rings[-1], rings[0]))
        faces = []
        for a, b in pairs:
            for k in range(segments):
                k1 = (k + 1) % segments
                if len(a) == 1:
                    faces.append((a[0], b[k], b[k1]))
                elif len(b) == 1:
                    faces.append((a[k], b[0], a[k1]))
                else:
                    faces.append((a[k], b[k], b[k1], a[k1]))
        # Faces must point outwards: the profile runs bottom to top.
        faces = [tuple(reversed(f)) for f in faces]
        return self.mesh("lathe", verts, faces, material, location, rotation, smooth=True,
                         subdivide=subdivide)

    def sphere(self, radius, location, material, rings=24, segments=48):
        profile = [(radius * math.sin(math.pi * i / rings), -radius * math.cos(math.pi * i / rings))
                   for i in range(rings + 1)]
        profile[0] = (0.0, -radius)
        profile[-1] = (0.0, radius)
        return self.lathe(profile, material, location, segments)

    def cylinder(self, radius, height, location, material, segments=48):
        """A closed cylinder standing on `location`."""
        profile = [(0.0, 0.0), (radius, 0.0), (radius, height), (0.0, height)]
        return self.lathe(profile, material, location, segments)

    def torus(self, major, minor, location, material, rotation=(0, 0, 0)):
        profile = [(major + minor * math.cos(2 * math.pi * i / 24), minor * math.sin(2 * math.pi * i / 24))
                   for i in range(24)]
        return self.lathe(profile, material, location, closed=True, rotation=rotation)

    def monkey(self, size, location, material, rotation):
        bm = bmesh.new()
        bmesh.ops.create_monkey(bm)
        bmesh.ops.scale(bm, vec=(size, size, size), verts=bm.verts)
        me = bpy.data.meshes.new(self._name("monkey"))
        bm.to_mesh(me)
        bm.free()
        verts = [tuple(v.co) for v in me.vertices]
        faces = [tuple(p.vertices) for p in me.polygons]
        bpy.data.meshes.remove(me)
        return self.mesh("monkey", verts, faces, material, location, rotation, smooth=True,
                         subdivide=2)

    def plane(self, size, location, material, rotation=(0, 0, 0)):
        sx, sy = size[0] / 2.0, size[1] / 2.0
        verts = [(-sx, -sy, 0), (sx, -sy, 0), (sx, sy, 0), (-sx, sy, 0)]
        return self.mesh("plane", verts, [(0, 1, 2, 3)], material, location, rotation)

    # Materials --------------------------------------------------------

    def material(self, stem, color, roughness=0.5, specular=0.5, metallic=0.0,
                 bump=0.0, bump_distance=0.02, roughness_range=None):
        """A principled BSDF material. `color` is an RGB tuple or a function
        (nodes, links, coordinates) -> (colour socket, height socket or None);
        a height socket drives a bump of strength `bump`, and with
        `roughness_range` (lo, hi) also the roughness."""
        mat = bpy.data.materials.new(self._name(stem))
        mat.use_nodes = True
        nodes, links = mat.node_tree.nodes, mat.node_tree.links
        bsdf = nodes["Principled BSDF"]
        bsdf.inputs["Roughness"].default_value = roughness
        bsdf.inputs["Specular"].default_value = specular
        bsdf.inputs["Metallic"].default_value = metallic
        if callable(color):
            coords = nodes.new("ShaderNodeTexCoord").outputs["Object"]
            col, height = color(nodes, links, coords)
            links.new(col, bsdf.inputs["Base Color"])
            if height is not None and bump > 0.0:
                b = nodes.new("ShaderNodeBump")
                b.inputs["Strength"].default_value = bump
                b.inputs["Distance"].default_value = bump_distance
                links.new(height, b.inputs["Height"])
                links.new(b.outputs["Normal"], bsdf.inputs["Normal"])
            if height is not None and roughness_range is not None:
                m = nodes.new("ShaderNodeMapRange")
                m.inputs["To Min"].default_value = roughness_range[0]
                m.inputs["To Max"].default_value = roughness_range[1]
                links.new(height, m.inputs["Value"])
                links.new(m.outputs["Result"], bsdf.inputs["Roughness"])
        else:
            bsdf.inputs["Base Color"].default_value = (*color, 1.0)
        return mat

    def jitter_color(self, rgb, amount=0.1):
        return tuple(min(max(c * (1.0 + self.rng.uniform(-amount, amount)), 0.0), 1.0) for c in rgb)

    # Lights and world -------------------------------------------------

    def area_light(self, location, target, size, energy, color=(1, 1, 1)):
        data = bpy.data.lights.new(self._name("area"), "AREA")
        data.shape = "RECTANGLE"
        data.size, data.size_y = size
        data.energy = energy
        data.color = color
        ob = bpy.data.objects.new(data.name, data)
        ob.matrix_world = look_at_matrix(location, target)
        bpy.context.scene.collection.objects.link(ob)

    def sun_light(self, direction_to_sun, strength, angle_deg, color=(1, 1, 1)):
        data = bpy.data.lights.new(self._name("sun"), "SUN")
        data.energy = strength
        data.angle = math.radians(angle_deg)
        data.color = color
        ob = bpy.data.objects.new(data.name, data)
        d = normalized(direction_to_sun)
        ob.matrix_world = look_at_matrix(d, (0.0, 0.0, 0.0))
        bpy.context.scene.collection.objects.link(ob)


def texture_color(kind, scale_, colors, **settings):
    """A colour function for `Builder.material`: a Blender procedural texture
    (noise, voronoi, wave, musgrave, magic, checker) through a colour ramp of
    `colors` [(position, rgb), ...]; its scalar output is also the height."""
    node_types = {
        "noise": "ShaderNodeTexNoise",
        "voronoi": "ShaderNodeTexVoronoi",
        "wave": "ShaderNodeTexWave",
        "musgrave": "ShaderNodeTexMusgrave",
        "magic": "ShaderNodeTexMagic",
        "checker": "ShaderNodeTexChecker",
    }

    def build(nodes, links, coords):
        tex = nodes.new(node_types[kind])
        for key, value in settings.items():
            # Socket names have spaces (`Detail_Scale` is "Detail Scale");
            # other keys are node properties (wave_type, feature, ...).
            socket = key.replace("_", " ")
            if socket in tex.inputs:
                tex.inputs[socket].default_value = value
            else:
                setattr(tex, key, value)
        tex.inputs["Scale"].default_value = scale_
        links.new(coords, tex.inputs["Vector"])
        scalar = tex.outputs["Distance" if kind == "voronoi" else "Fac"]
        ramp = nodes.new("ShaderNodeValToRGB")
        elements = ramp.color_ramp.elements
        while len(elements) < len(colors):
            elements.new(0.5)
        for element, (position, rgb) in zip(elements, colors):
            element.position = position
            element.color = (*rgb, 1.0)
        links.new(scalar, ramp.inputs["Fac"])
        return ramp.outputs["Color"], scalar

    return build


def brick_color(scale_, brick, mortar, brick_width=0.5, row_height=0.25, mortar_size=0.02,
                offset=0.5, variation=None, vertical=False):
    """A colour function: Blender's brick texture (bricks `brick` and its
    variant, `mortar`), optionally modulated by noise `variation` (scale,
    strength) for weathering; height is the brick/mortar mask. The texture
    lies in the x-y plane; `vertical` turns it into the x-z plane (walls)."""
    b1, b2 = brick

    def build(nodes, links, coords):
        if vertical:
            mapping = nodes.new("ShaderNodeMapping")
            mapping.inputs["Rotation"].default_value = (math.pi / 2.0, 0.0, 0.0)
            links.new(coords, mapping.inputs["Vector"])
            coords = mapping.outputs["Vector"]
        tex = nodes.new("ShaderNodeTexBrick")
        tex.offset = offset
        tex.inputs["Scale"].default_value = scale_
        tex.inputs["Color1"].default_value = (*b1, 1.0)
        tex.inputs["Color2"].default_value = (*b2, 1.0)
        tex.inputs["Mortar"].default_value = (*mortar, 1.0)
        tex.inputs["Mortar Size"].default_value = mortar_size
        tex.inputs["Brick Width"].default_value = brick_width
        tex.inputs["Row Height"].default_value = row_height
        links.new(coords, tex.inputs["Vector"])
        col = tex.outputs["Color"]
        if variation is not None:
            noise = nodes.new("ShaderNodeTexNoise")
            noise.inputs["Scale"].default_value = variation[0]
            noise.inputs["Detail"].default_value = 6.0
            links.new(coords, noise.inputs["Vector"])
            mix = nodes.new("ShaderNodeMixRGB")
            mix.blend_type = "MULTIPLY"
            mix.inputs["Fac"].default_value = variation[1]
            links.new(col, mix.inputs["Color1"])
            links.new(noise.outputs["Color"], mix.inputs["Color2"])
            col = mix.outputs["Color"]
        # Mortar is recessed: height 1 on bricks, 0 in the joints.
        height = nodes.new("ShaderNodeMath")
        height.operation = "SUBTRACT"
        height.inputs[0].default_value = 1.0
        links.new(tex.outputs["Fac"], height.inputs[1])
        return col, height.outputs["Value"]

    return build


def look_at_matrix(eye, target, roll=0.0, up=(0.0, 0.0, 1.0)):
    """Blender world_from_cam of a camera (or light) at `eye` looking at
    `target` (Blender cameras look down -Z with +Y up), rolled by `roll` rad."""
    forward = normalized(sub(target, eye))
    right = cross(forward, up)
    if dot(right, right) < 1e-12:
        right = (1.0, 0.0, 0.0)
    right = normalized(right)
    cam_up = cross(right, forward)
    c, s = math.cos(roll), math.sin(roll)
    right, cam_up = add(scale(right, c), scale(cam_up, s)), add(scale(cam_up, c), scale(right, -s))
    z = scale(forward, -1.0)
    return Matrix((
        (right[0], cam_up[0], z[0], eye[0]),
        (right[1], cam_up[1], z[1], eye[1]),
        (right[2], cam_up[2], z[2], eye[2]),
        (0.0, 0.0, 0.0, 1.0),
    ))


def set_world(color=None, strength=1.0, sky=None):
    """World: a uniform colour, or Blender's Nishita sky `sky` = (sun
    elevation deg, sun rotation deg) without its sun disc (a sun lamp
    lights the scene instead, which samples with far less noise)."""
    world = bpy.data.worlds.new("world")
    world.use_nodes = True
    nodes, links = world.node_tree.nodes, world.node_tree.links
    bg = nodes["Background"]
    bg.inputs["Strength"].default_value = strength
    if sky is None:
        bg.inputs["Color"].default_value = (*color, 1.0)
    else:
        tex = nodes.new("ShaderNodeTexSky")
        tex.sky_type = "NISHITA"
        tex.sun_disc = False
        tex.sun_elevation = math.radians(sky[0])
        tex.sun_rotation = math.radians(sky[1])
        tex.air_density = 1.0
        tex.dust_density = 2.0
        links.new(tex.outputs["Color"], bg.inputs["Color"])
    bpy.context.scene.world = world


def jittered(rng, eye, target, position_sigma, target_sigma, roll_sigma_deg):
    """Hand-held jitter: Gaussian offsets of the eye and the aim point, and a roll."""
    eye = tuple(e + rng.gauss(0.0, position_sigma) for e in eye)
    target = tuple(t + rng.gauss(0.0, target_sigma) for t in target)
    return eye, target, math.radians(rng.gauss(0.0, roll_sigma_deg))


# --------------------------------------------------------------------------
# The scenes. Each builds geometry, materials, lights and world, and returns
# (camera poses [(eye, target, roll)], lens mm on a 36 mm wide sensor,
# Filmic exposure).


def build_table(b, views):
    """Indoor: a wooden table with matte objects in an open-topped room."""
    rng = b.rng
    floor = b.material("floor", brick_color(2.0, ((0.42, 0.27, 0.15), (0.30, 0.18, 0.10)),
                                            (0.12, 0.08, 0.05), brick_width=1.2, row_height=0.12,
                                            mortar_size=0.004, offset=0.37, variation=(6.0, 0.6)),
                       roughness=0.6, bump=0.3, bump_distance=0.003)
    b.plane((8.0, 8.0), (0, 0, 0), floor)
    plaster = b.material("plaster", texture_color("noise", 6.0, [(0.3, (0.42, 0.40, 0.36)),
                                                                 (0.7, (0.52, 0.50, 0.45))],
                                                  Detail=8.0, Roughness=0.6),
                         roughness=0.9, bump=0.15, bump_distance=0.01)
    paper = b.material("wallpaper", texture_color("wave", 3.0, [(0.4, (0.35, 0.45, 0.42)),
                                                                (0.6, (0.55, 0.62, 0.55))],
                                                  wave_type="BANDS", bands_direction="X",
                                                  Distortion=2.0, Detail=4.0),
                       roughness=0.8)
    b.box((8.0, 0.1, 2.6), (0, 4.0, 1.3), paper)
    b.box((8.0, 0.1, 2.6), (0, -4.0, 1.3), plaster)
    b.box((0.1, 8.0, 2.6), (4.0, 0, 1.3), plaster)
    b.box((0.1, 8.0, 2.6), (-4.0, 0, 1.3), plaster)
    # A cupboard against the back wall and a chair give depth variety.
    cupboard = b.material("cupboard", texture_color("noise", 14.0, [(0.4, (0.30, 0.05, 0.03)),
                                                                    (0.6, (0.40, 0.08, 0.05))]),
                          roughness=0.7)
    b.box((1.6, 0.5, 1.2), (-1.2, 3.7, 0.6), cupboard)
    b.box((0.45, 0.45, 0.05), (0.9, 0.95, 0.45), cupboard)
    b.box((0.45, 0.05, 0.5), (0.9, 1.15, 0.72), cupboard)

    wood = b.material("wood", texture_color("wave", 2.5, [(0.0, (0.30, 0.17, 0.08)),
                                                          (0.5, (0.42, 0.25, 0.12)),
                                                          (1.0, (0.22, 0.12, 0.06))],
                                            wave_type="RINGS", Distortion=6.0, Detail=3.0),
                      roughness=0.55, bump=0.05)
    top_z = 0.75
    b.box((1.4, 0.9, 0.04), (0, 0, top_z - 0.02), wood)
    for x in (-0.64, 0.64):
        for y in (-0.39, 0.39):
            b.box((0.05, 0.05, top_z - 0.04), (x, y, (top_z - 0.04) / 2.0), wood)

    # Objects in a 3x2 grid of slots, shuffled by the seed.
    slots = [(x, y) for x in (-0.45, 0.0, 0.45) for y in (-0.2, 0.2)]
    rng.shuffle(slots)

    def slot():
        x, y = slots.pop()
        return x + rng.uniform(-0.05, 0.05), y + rng.uniform(-0.04, 0.04)

    x, y = slot()
    z = top_z
    for i in range(3):
        w, d, h = rng.uniform(0.18, 0.24), rng.uniform(0.13, 0.17), rng.uniform(0.025, 0.05)
        hue = b.jitter_color(((0.20, 0.25, 0.55), (0.55, 0.20, 0.15), (0.25, 0.45, 0.22))[i], 0.2)
        cover = b.material("book", texture_color("noise", 60.0, [(0.3, scale(hue, 0.8)), (0.7, hue)],
                                                 Detail=10.0), roughness=0.85, bump=0.1,
                           bump_distance=0.002)
        b.box((w, d, h), (x, y, z + h / 2.0), cover, rotation=(0, 0, rng.uniform(-0.3, 0.3)))
        z += h
    x, y = slot()
    bowl_mat = b.material("bowl", texture_color("voronoi", 25.0, [(0.05, (0.15, 0.25, 0.45)),
                                                                   (0.4, (0.85, 0.82, 0.72))]),
                          roughness=0.7)
    bowl = [(0.0, 0.0), (0.05, 0.0), (0.09, 0.03), (0.12, 0.07), (0.125, 0.075), (0.11, 0.068),
            (0.08, 0.035), (0.0, 0.012)]
    b.lathe(bowl, bowl_mat, (x, y, top_z))
    for k in range(3):
        fruit = b.material("fruit", texture_color("noise", 80.0, [(0.3, (0.75, 0.35, 0.05)),
                                                                   (0.7, (0.85, 0.45, 0.08))]),
                           roughness=0.65, bump=0.3, bump_distance=0.002)
        a = 2.0 * math.pi * k / 3.0
        b.sphere(0.035, (x + 0.04 * math.cos(a), y + 0.04 * math.sin(a), top_z + 0.045), fruit)
    x, y = slot()
    vase = b.material("vase", texture_color("musgrave", 8.0, [(0.3, (0.55, 0.50, 0.40)),
                                                              (0.7, (0.25, 0.30, 0.35))],
                                            Detail=6.0, Dimension=1.0),
                      roughness=0.8)
    profile = [(0.0, 0.0), (0.05, 0.0), (0.08, 0.06), (0.075, 0.14), (0.035, 0.22),
               (0.04, 0.27), (0.03, 0.27), (0.0, 0.22)]
    b.lathe(profile, vase, (x, y, top_z))
    x, y = slot()
    card = b.material("cardboard", texture_color("noise", 30.0, [(0.35, (0.50, 0.38, 0.22)),
                                                                 (0.65, (0.62, 0.48, 0.30))],
                                                 Detail=4.0), roughness=0.9)
    b.box((0.2, 0.14, 0.12), (x, y, top_z + 0.06), card, rotation=(0, 0, rng.uniform(0, math.pi)))
    x, y = slot()
    ring = b.material("ring", texture_color("checker", 12.0, [(0.0, (0.8, 0.75, 0.2)),
                                                              (1.0, (0.15, 0.15, 0.15))]),
                      roughness=0.75)
    b.torus(0.07, 0.025, (x, y, top_z + 0.025), ring)
    x, y = slot()
    mug = b.material("mug", (0.78, 0.76, 0.70), roughness=0.8)
    b.cylinder(0.045, 0.1, (x, y, top_z), mug)
    b.torus(0.03, 0.008, (x + 0.05, y, top_z + 0.05), mug, rotation=(math.pi / 2.0, 0, 0))

    b.area_light((0.3, -0.4, 2.5), (0.0, 0.0, 0.7), (1.6, 1.2), 260.0, color=(1.0, 0.96, 0.9))
    b.area_light((-3.2, -1.0, 1.9), (0.0, 0.0, 0.8), (1.5, 1.0), 180.0, color=(0.9, 0.95, 1.0))
    set_world(color=(0.45, 0.5, 0.6), strength=0.6)

    poses = []
    for i in range(views):
        a = math.radians(-70.0 + 140.0 * i / (views - 1))
        r = 1.3 + 0.08 * math.sin(3.0 * a)
        eye = (r * math.sin(a), -r * math.cos(a), 1.4 + 0.08 * math.cos(2.0 * a))
        poses.append(jittered(rng, eye, (0.0, 0.0, top_z + 0.05), 0.02, 0.04, 1.5))
    return poses, 30.0, -0.6


def build_facade(b, views):
    """Outdoor architecture: a brick facade with windows, columns and relief,
    glossy glass and marble, cobbled ground, under a sky with a low sun."""
    rng = b.rng
    cobbles = b.material("cobbles", texture_color("voronoi", 6.0, [(0.0, (0.12, 0.11, 0.10)),
                                                                   (0.12, (0.38, 0.36, 0.33)),
                                                                   (0.5, (0.50, 0.47, 0.43))],
                                                  feature="DISTANCE_TO_EDGE"),
                         roughness=0.75, bump=0.6, bump_distance=0.02)
    b.plane((40.0, 30.0), (0, 0, 0), cobbles)
    bricks = b.material("bricks", brick_color(1.6, ((0.50, 0.22, 0.14), (0.40, 0.16, 0.10)),
                                              (0.55, 0.52, 0.48), brick_width=0.5, row_height=0.22,
                                              mortar_size=0.015, variation=(3.0, 0.5), vertical=True),
                        roughness=0.85, bump=0.5, bump_distance=0.02)
    wall_y, wall_w, wall_h = 6.0, 14.0, 9.0
    b.box((wall_w, 0.6, wall_h), (0, wall_y + 0.3, wall_h / 2.0), bricks)
    stone = b.material("stone", texture_color("noise", 3.0, [(0.3, (0.55, 0.53, 0.48)),
                                                             (0.7, (0.70, 0.68, 0.62))], Detail=8.0),
                       roughness=0.7, bump=0.3, bump_distance=0.01)
    b.box((wall_w + 0.2, 0.2, 1.0), (0, wall_y - 0.1, 0.5), stone)
    for z in (3.9, 6.55):
        b.box((wall_w, 0.18, 0.22), (0, wall_y - 0.09, z), stone)
    b.box((wall_w + 0.6, 0.8, 0.35), (0, wall_y - 0.1, wall_h - 0.175), stone)
    for k in range(28):
        x = -wall_w / 2.0 + 0.25 + k * (wall_w - 0.5) / 27.0
        b.box((0.12, 0.15, 0.14), (x, wall_y - 0.075 - 0.1, wall_h - 0.42), stone)

    glass = b.material("glass", (0.05, 0.07, 0.09), roughness=0.04, specular=0.9)
    frame = b.material("frame", (0.85, 0.85, 0.82), roughness=0.3, specular=0.5)
    for z0 in (4.5, 7.0):
        for k in range(5):
            x = -5.6 + 2.8 * k
            w, h = 1.2, 1.6
            b.box((w, 0.06, h), (x, wall_y - 0.03, z0 + h / 2.0), glass)
            for dx in (-w / 2.0, 0.0, w / 2.0):
                b.box((0.07, 0.1, h), (x + dx, wall_y - 0.05, z0 + h / 2.0), frame)
            for dz in (0.0, h * 0.62, h):
                b.box((w + 0.07, 0.1, 0.07), (x, wall_y - 0.05, z0 + dz), frame)
            b.box((w + 0.3, 0.22, 0.08), (x, wall_y - 0.11, z0 - 0.06), stone)
    # Ground floor: a door between columns, windows to the sides.
    door = b.material("door", texture_color("wave", 4.0, [(0.0, (0.18, 0.09, 0.05)),
                                                          (1.0, (0.30, 0.16, 0.08))],
                                            wave_type="BANDS", bands_direction="Z", Distortion=3.0),
                      roughness=0.25, specular=0.6)
    b.box((1.6, 0.08, 2.6), (0, wall_y - 0.04, 1.0 + 1.3), door)
    for x in (-5.6, -2.8, 2.8, 5.6):
        b.box((1.2, 0.06, 1.5), (x, wall_y - 0.03, 1.5 + 0.75), glass)
        b.box((1.5, 0.22, 0.08), (x, wall_y - 0.11, 1.46), stone)
    marble = b.material("marble", texture_color("wave", 1.5, [(0.0, (0.80, 0.79, 0.76)),
                                                              (0.5, (0.92, 0.91, 0.88)),
                                                              (1.0, (0.62, 0.60, 0.58))],
                                                wave_type="BANDS", Distortion=12.0, Detail=6.0,
                                                Detail_Scale=2.0),
                        roughness=0.15, specular=0.6)
    for x in (-1.9, -1.1, 1.1, 1.9):
        b.box((0.7, 0.7, 0.3), (x, wall_y - 0.9, 1.15), marble)
        b.cylinder(0.26, 3.2, (x, wall_y - 0.9, 1.3), marble)
        b.box((0.7, 0.7, 0.25), (x, wall_y - 0.9, 4.62), marble)
    b.box((4.8, 1.2, 0.5), (0, wall_y - 0.75, 5.0), marble)
    for k in range(3):
        b.box((5.0 - 0.3 * k, 1.6 - 0.35 * k, 0.333), (0, wall_y - 0.9 + 0.175 * k, 0.1665 + 0.333 * k), stone)
    # Street furniture in front: a lamp post and a planter, for occlusions.
    metal = b.material("metal", (0.25, 0.26, 0.27), roughness=0.3, metallic=1.0)
    b.cylinder(0.07, 3.4, (-3.6, 2.5, 0.0), metal)
    b.sphere(0.2, (-3.6, 2.5, 3.55), frame)
    planter = b.material("planter", texture_color("noise", 10.0, [(0.3, (0.30, 0.30, 0.32)),
                                                                  (0.7, (0.42, 0.42, 0.44))]),
                         roughness=0.8)
    b.box((1.2, 0.8, 0.6), (3.4, 3.0, 0.3), planter)
    leaves = b.material("leaves", texture_color("voronoi", 30.0, [(0.0, (0.03, 0.10, 0.02)),
                                                                  (0.3, (0.12, 0.32, 0.06))]),
                        roughness=0.6, bump=1.0, bump_distance=0.03)
    b.sphere(0.5, (3.4, 3.0, 0.95), leaves)

    sun_azimuth = math.radians(rng.uniform(200.0, 240.0))
    sun_elevation = math.radians(rng.uniform(28.0, 40.0))
    to_sun = (math.cos(sun_elevation) * math.cos(sun_azimuth),
              math.cos(sun_elevation) * math.sin(sun_azimuth), math.sin(sun_elevation))
    b.sun_light(to_sun, 4.0, 1.5, color=(1.0, 0.95, 0.85))
    set_world(strength=0.35, sky=(math.degrees(sun_elevation), math.degrees(sun_azimuth)))

    poses = []
    for i in range(views):
        x = -4.5 + 9.0 * i / (views - 1)
        eye = (x, -1.2 + 0.3 * math.sin(1.3 * i), 1.65)
        target = (x * 0.75 + rng.uniform(-0.6, 0.6), wall_y, 3.4 + rng.uniform(-0.3, 0.5))
        poses.append(jittered(rng, eye, target, 0.03, 0.1, 1.5))
    return poses, 26.0, -1.0


def build_object(b, views):
    """A single glossy object on a marble plinth, a full orbit around it."""
    rng = b.rng
    terrazzo = b.material("terrazzo", texture_color("voronoi", 40.0, [(0.0, (0.05, 0.05, 0.05)),
                                                                      (0.2, (0.30, 0.28, 0.26)),
                                                                      (0.5, (0.42, 0.40, 0.37))]),
                          roughness=0.45, specular=0.5)
    b.lathe([(7.0, 0.0), (0.0, 0.0)], terrazzo, (0, 0, 0), segments=96)
    plinth = b.material("plinth", texture_color("musgrave", 3.0, [(0.3, (0.30, 0.32, 0.35)),
                                                                  (0.7, (0.55, 0.56, 0.58))],
                                                Detail=8.0, Dimension=0.5),
                        roughness=0.3, specular=0.6)
    b.box((0.8, 0.8, 0.9), (0, 0, 0.45), plinth)
    glaze = b.material("glaze", texture_color("voronoi", 9.0, [(0.1, (0.05, 0.22, 0.35)),
                                                               (0.5, (0.75, 0.45, 0.12))],
                                              feature="F1"),
                       roughness=0.12, specular=0.7)
    # bmesh's monkey stands along +Z facing -Y (z within +-0.98 of its
    # centre): on the plinth, head tilted back by 12 degrees.
    b.monkey(0.32, (0, 0, 0.9 + 0.3), glaze, rotation=(math.radians(-12.0), 0.0,
                                                        math.radians(rng.uniform(-20.0, 20.0))))
    # A ring of pillars far behind, so every view has a background.
    pillar = b.material("pillar", texture_color("noise", 2.0, [(0.3, (0.45, 0.40, 0.35)),
                                                               (0.7, (0.62, 0.56, 0.48))], Detail=10.0),
                        roughness=0.8, bump=0.2)
    for k in range(8):
        a = 2.0 * math.pi * (k + rng.uniform(-0.15, 0.15)) / 8.0
        b.box((0.6, 0.6, rng.uniform(2.0, 3.2)), (5.0 * math.cos(a), 5.0 * math.sin(a), 1.3), pillar,
              rotation=(0, 0, a))
    b.area_light((2.0, -2.0, 3.0), (0.0, 0.0, 1.0), (1.5, 1.5), 250.0, color=(1.0, 0.95, 0.88))
    b.area_light((-2.5, 1.0, 2.0), (0.0, 0.0, 1.0), (2.0, 1.0), 150.0, color=(0.85, 0.9, 1.0))
    set_world(color=(0.55, 0.58, 0.62), strength=0.5)

    poses = []
    for i in range(views):
        a = 2.0 * math.pi * i / views + 0.3
        r = 2.1 + 0.15 * math.sin(2.0 * a)
        eye = (r * math.cos(a), r * math.sin(a), 2.0 + 0.35 * math.sin(3.0 * a))
        poses.append(jittered(rng, eye, (0.0, 0.0, 1.18), 0.02, 0.03, 1.5))
    return poses, 35.0, -0.6


def build_shelf(b, views):
    """A cluttered bookshelf: matte books and boxes, glossy jars, metal tins,
    a varnished floor, against a patterned wall."""
    rng = b.rng
    floor = b.material("floor", brick_color(1.5, ((0.55, 0.38, 0.22), (0.45, 0.30, 0.16)),
                                            (0.2, 0.13, 0.08), brick_width=1.5, row_height=0.1,
                                            mortar_size=0.003, offset=0.3, variation=(8.0, 0.5)),
                       roughness=0.2, specular=0.6, bump=0.2, bump_distance=0.002)
    b.plane((6.0, 6.0), (0, -1.5, 0), floor)
    paper = b.material("wallpaper", texture_color("magic", 6.0, [(0.2, (0.50, 0.42, 0.38)),
                                                                 (0.8, (0.70, 0.64, 0.55))],
                                                  turbulence_depth=3), roughness=0.85)
    b.box((6.0, 0.1, 2.8), (0, 0.45, 1.4), paper)
    b.box((0.1, 6.0, 2.8), (-2.2, -1.5, 1.4), b.material("side wall", (0.70, 0.68, 0.62), roughness=0.9))
    wood = b.material("shelf wood", texture_color("wave", 3.0, [(0.0, (0.35, 0.22, 0.12)),
                                                                (0.5, (0.48, 0.32, 0.18)),
                                                                (1.0, (0.28, 0.17, 0.09))],
                                                  wave_type="RINGS", Distortion=8.0, Detail=3.0),
                      roughness=0.5, specular=0.3, bump=0.05)
    width, depth, height, board = 1.6, 0.35, 1.9, 0.025
    b.box((board, depth, height), (-width / 2.0, 0.2, height / 2.0), wood)
    b.box((board, depth, height), (width / 2.0, 0.2, height / 2.0), wood)
    b.box((width, 0.01, height), (0, 0.38, height / 2.0), wood)
    shelf_z = [0.05, 0.45, 0.85, 1.25, 1.65, height - board / 2.0]
    for z in shelf_z:
        b.box((width, depth, board), (0, 0.2, z), wood)

    book_hues = [(0.55, 0.10, 0.08), (0.10, 0.20, 0.45), (0.15, 0.35, 0.15), (0.75, 0.60, 0.20),
                 (0.25, 0.12, 0.30), (0.80, 0.78, 0.70), (0.12, 0.12, 0.12)]
    for level, z in enumerate(shelf_z[:-1]):
        x = -width / 2.0 + board
        base = z + board / 2.0
        clearance = shelf_z[level + 1] - board / 2.0 - base - 0.02
        while True:
            kind = rng.choice(["books", "books", "jar", "tin", "box", "plant"])
            if kind == "books":
                n = rng.randint(3, 9)
                for _ in range(n):
                    w = rng.uniform(0.02, 0.05)
                    h = min(rng.uniform(0.17, 0.30), clearance)
                    d = rng.uniform(0.15, 0.24)
                    if x + w > width / 2.0 - board:
                        break
                    hue = b.jitter_color(rng.choice(book_hues), 0.25)
                    glossy = rng.random() < 0.3
                    mat = b.material("book", texture_color("noise", 90.0, [(0.35, scale(hue, 0.85)),
                                                                           (0.65, hue)], Detail=6.0),
                                     roughness=0.25 if glossy else 0.8, specular=0.5)
                    b.box((w, d, h), (x + w / 2.0, 0.37 - d / 2.0 - 0.01, base + h / 2.0), mat)
                    x += w + 0.002
                x += rng.uniform(0.01, 0.05)
                continue
            size = {"jar": 0.12, "tin": 0.09, "box": 0.2, "plant": 0.16}[kind]
            if x + size > width / 2.0 - board:
                break
            cx, cy = x + size / 2.0, 0.2 + rng.uniform(-0.03, 0.03)
            if kind == "jar":
                h = min(rng.uniform(0.12, 0.2), clearance)
                r = size / 2.0
                glaze = b.material("jar", texture_color("wave", 12.0, [(0.3, b.jitter_color((0.15, 0.35, 0.50), 0.3)),
                                                                       (0.7, (0.85, 0.82, 0.75))],
                                                        wave_type="BANDS", bands_direction="Z"),
                                   roughness=0.08, specular=0.7)
                b.lathe([(0.0, 0.0), (r * 0.8, 0.0), (r, h * 0.25), (r, h * 0.8), (r * 0.7, h),
                         (r * 0.72, h * 1.05), (0.0, h * 1.05)], glaze, (cx, cy, base))
            elif kind == "tin":
                h = min(rng.uniform(0.08, 0.16), clearance)
                tin = b.material("tin", b.jitter_color((0.7, 0.7, 0.72), 0.1), roughness=0.25, metallic=1.0)
                b.cylinder(size / 2.0, h, (cx, cy, base), tin)
            elif kind == "box":
                h = min(rng.uniform(0.08, 0.2), clearance)
                mat = b.material("box", texture_color("checker", 20.0, [(0.0, b.jitter_color((0.8, 0.3, 0.2), 0.3)),
                                                                        (1.0, (0.9, 0.88, 0.8))]),
                                 roughness=0.7)
                b.box((size, 0.22, h), (cx, cy, base + h / 2.0), mat, rotation=(0, 0, rng.uniform(-0.2, 0.2)))
            else:
                pot = b.material("pot", texture_color("noise", 40.0, [(0.4, (0.55, 0.25, 0.12)),
                                                                      (0.6, (0.65, 0.32, 0.16))]),
                                 roughness=0.85)
                ph = min(0.11, clearance)
                b.lathe([(0.0, 0.0), (0.05, 0.0), (0.07, ph), (0.0, ph)], pot, (cx, cy, base))
                leaves = b.material("leaves", texture_color("voronoi", 60.0, [(0.0, (0.03, 0.12, 0.03)),
                                                                              (0.3, (0.15, 0.40, 0.10))]),
                                    roughness=0.5, bump=1.0, bump_distance=0.01)
                b.sphere(min(0.08, (clearance - ph) / 2.0), (cx, cy, base + ph + min(0.06, (clearance - ph) / 2.0)),
                         leaves)
            x += size + rng.uniform(0.01, 0.04)
    # A glossy globe on top of the shelf.
    globe = b.material("globe", texture_color("musgrave", 4.0, [(0.45, (0.10, 0.25, 0.55)),
                                                                (0.55, (0.35, 0.50, 0.20))], Detail=6.0),
                       roughness=0.15, specular=0.7)
    b.sphere(0.13, (0.4, 0.2, height + 0.14), globe)

    b.area_light((0.2, -1.6, 1.6), (0.0, 0.2, 0.9), (2.0, 1.4), 300.0, color=(1.0, 0.95, 0.88))
    b.sun_light((0.6, -0.5, 0.45), 2.5, 3.0, color=(1.0, 0.92, 0.8))
    set_world(color=(0.5, 0.52, 0.55), strength=0.5)

    poses = []
    for i in range(views):
        t = i / (views - 1)
        eye = (-0.8 + 1.6 * t, -1.55 + 0.3 * math.sin(math.pi * t), 1.25 + 0.25 * math.sin(2.3 * math.pi * t))
        target = (eye[0] * 0.5, 0.2, 0.95 + 0.3 * math.sin(1.7 * math.pi * t))
        poses.append(jittered(rng, eye, target, 0.02, 0.05, 2.0))
    return poses, 28.0, -0.8


SCENES = {
    "table": build_table,
    "facade": build_facade,
    "object": build_object,
    "shelf": build_shelf,
}


# --------------------------------------------------------------------------
# Rendering.


def reset_scene():
    """The factory startup scene without its cube, light and camera."""
    for ob in list(bpy.data.objects):
        bpy.data.objects.remove(ob)
    return bpy.context.scene


def configure_render(scene, args):
    """Cycles on the CPU with fixed sampling (docs/heldout.md "Render
    settings"); returns the compositor node that writes the Depth pass."""
    r = scene.render
    r.engine = "CYCLES"
    r.resolution_x, r.resolution_y, r.resolution_percentage = args.width, args.height, 100
    r.pixel_aspect_x = r.pixel_aspect_y = 1.0
    r.threads_mode = "FIXED"
    r.threads = args.threads
    r.use_persistent_data = True
    r.use_motion_blur = False
    r.image_settings.file_format = "PNG"
    r.image_settings.color_mode = "RGB"
    r.image_settings.color_depth = "8"
    r.image_settings.compression = 90
    r.film_transparent = False
    c = scene.cycles
    c.device = "CPU"
    c.use_adaptive_sampling = False
    c.use_denoising = False
    c.use_animated_seed = False
    c.max_bounces = 4
    c.diffuse_bounces = 2
    c.glossy_bounces = 2
    c.transmission_bounces = 0
    c.transparent_max_bounces = 0
    c.volume_bounces = 0
    c.caustics_reflective = False
    c.caustics_refractive = False
    c.sample_clamp_direct = 0.0
    c.sample_clamp_indirect = 4.0
    c.blur_glossy = 1.0
    scene.view_settings.view_transform = "Filmic"
    scene.view_settings.look = "Medium High Contrast"
    scene.view_layers[0].use_pass_z = True

    # Compositor: the Depth pass to a float EXR (only for the depth pass render).
    scene.use_nodes = True
    tree = scene.node_tree
    for n in list(tree.nodes):
        tree.nodes.remove(n)
    layers = tree.nodes.new("CompositorNodeRLayers")
    composite = tree.nodes.new("CompositorNodeComposite")
    tree.links.new(layers.outputs["Image"], composite.inputs["Image"])
    out = tree.nodes.new("CompositorNodeOutputFile")
    out.format.file_format = "OPEN_EXR"
    out.format.color_depth = "32"
    out.format.color_mode = "RGB"
    out.format.exr_codec = "ZIP"
    out.file_slots[0].path = "depth_"
    tree.links.new(layers.outputs["Depth"], out.inputs[0])
    return out


def render_color(scene, path, samples, seed, exposure):
    c = scene.cycles
    c.samples = samples
    c.seed = seed
    c.filter_width = 1.5
    scene.render.use_compositing = False
    scene.view_settings.exposure = exposure
    scene.render.filepath = path
    bpy.ops.render.render(write_still=True)
    strip_png_text(path)


def strip_png_text(path):
    """Drop the PNG text chunks: Blender writes the date and Cycles' render
    times there, which would make identical renders differ."""
    with open(path, "rb") as f:
        data = f.read()
    out, pos = bytearray(data[:8]), 8
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        end = pos + 12 + length
        if data[pos + 4:pos + 8] not in (b"tEXt", b"zTXt", b"iTXt"):
            out += data[pos:end]
        pos = end
    write_atomic(path, bytes(out))


def render_depth(scene, depth_node, tmp_dir, width, height):
    """The Depth pass at pixel centres: top row first, 0 where nothing is hit."""
    c = scene.cycles
    c.samples = 1
    c.seed = 0
    c.filter_width = 0.01
    scene.render.use_compositing = True
    depth_node.base_path = tmp_dir
    scene.frame_set(1)
    bpy.ops.render.render(write_still=False)
    path = os.path.join(tmp_dir, "depth_0001.exr")
    image = bpy.data.images.load(path, check_existing=False)
    if tuple(image.size) != (width, height):
        raise RuntimeError(f"{path}: depth pass is {tuple(image.size)}, expected {(width, height)}")
    pixels = array("f", bytes(4 * 4 * width * height))
    image.pixels.foreach_get(pixels)
    bpy.data.images.remove(image)
    os.remove(path)
    # Blender images run bottom-to-top, RGBA; the pass is in R.
    depth = array("f", bytes(4 * width * height))
    for row in range(height):
        src = (height - 1 - row) * width * 4
        depth[row * width:(row + 1) * width] = pixels[src:src + width * 4:4]
    for i, d in enumerate(depth):
        if not (0.0 < d < SKY_DEPTH):
            depth[i] = 0.0
    return depth


def read_rgb(path, width, height):
    """An 8-bit image as bytes RGB, top row first."""
    image = bpy.data.images.load(path, check_existing=False)
    pixels = array("f", bytes(4 * 4 * width * height))
    image.pixels.foreach_get(pixels)
    bpy.data.images.remove(image)
    rgb = bytearray(3 * width * height)
    for row in range(height):
        src = (height - 1 - row) * width * 4
        dst = row * width * 3
        for col in range(width):
            p = src + 4 * col
            q = dst + 3 * col
            rgb[q] = int(pixels[p] * 255.0 + 0.5)
            rgb[q + 1] = int(pixels[p + 1] * 255.0 + 0.5)
            rgb[q + 2] = int(pixels[p + 2] * 255.0 + 0.5)
    return rgb


# --------------------------------------------------------------------------
# Writers.


def write_atomic(path, data):
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def write_pfm(path, depth, width, height):
    """1-channel little-endian PFM, rows bottom-to-top (formats.md "PFM")."""
    rows = [depth[row * width:(row + 1) * width] for row in range(height - 1, -1, -1)]
    body = b"".join(r.tobytes() if sys.byteorder == "little" else _swapped(r) for r in rows)
    write_atomic(path, f"Pf\n{width} {height}\n-1\n".encode() + body)


def _swapped(a):
    b = array("f", a)
    b.byteswap()
    return b.tobytes()


def fmt(x):
    return repr(float(x))


def write_cam(path, camera, depth_min, depth_max):
    r, t = camera.cam_from_world_rot, camera.translation
    lines = ["extrinsic"]
    for i in range(3):
        lines.append(" ".join(fmt(v) for v in (*r[i], t[i])))
    lines += ["0.0 0.0 0.0 1.0", "", "intrinsic",
              f"{fmt(camera.focal)} 0.0 {fmt(camera.cx)}",
              f"0.0 {fmt(camera.focal)} {fmt(camera.cy)}",
              "0.0 0.0 1.0", "",
              f"{fmt(depth_min)} {fmt((depth_max - depth_min) / (DEPTH_NUM - 1))} {DEPTH_NUM} {fmt(depth_max)}"]
    write_atomic(path, ("\n".join(lines) + "\n").encode())


def write_ply(path, points, colors):
    header = ("ply\nformat binary_little_endian 1.0\ncomment held-out GT cloud (scripts/heldout)\n"
              f"element vertex {len(points)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    record = struct.Struct("<fffBBB")
    body = bytearray(record.size * len(points))
    for i, (p, c) in enumerate(zip(points, colors)):
        record.pack_into(body, i * record.size, p[0], p[1], p[2], c[0], c[1], c[2])
    write_atomic(path, header.encode() + bytes(body))


# --------------------------------------------------------------------------
# Sparse model, view selection and GT cloud from the GT depth.


def sparse_points(rng, cameras, depths, colors):
    """3D points sampled from every view's GT depth on a jittered grid, with
    the track of views that see them (the source view and every view whose
    depth agrees). Points seen by one view only are dropped, as COLMAP
    cannot triangulate them."""
    points = []
    for v, (camera, depth) in enumerate(zip(cameras, depths)):
        w, h = camera.width, camera.height
        oc, orow = rng.randrange(SPARSE_STRIDE), rng.randrange(SPARSE_STRIDE)
        for row in range(orow, h, SPARSE_STRIDE):
            for col in range(oc, w, SPARSE_STRIDE):
                d = depth[row * w + col]
                if d <= 0.0:
                    continue
                p = camera.backproject(col, row, d)
                track = [u for u in range(len(cameras))
                         if u == v or visible_in(cameras[u], depths[u], p)]
                if len(track) >= 2:
                    q = 3 * (row * w + col)
                    points.append((p, tuple(colors[v][q:q + 3]), track))
    return points


def pair_scores(cameras, points):
    """scores[i][j]: colmap2mvsnet's view-selection score of view j for i."""
    n = len(cameras)
    scores = [[0.0] * n for _ in range(n)]
    for p, _, track in points:
        rays = [sub(cameras[v].center, p) for v in track]
        norms = [math.sqrt(dot(r, r)) for r in rays]
        for a in range(len(track)):
            for b_ in range(a + 1, len(track)):
                cos = dot(rays[a], rays[b_]) / (norms[a] * norms[b_])
                w = triangulation_weight(math.degrees(math.acos(min(max(cos, -1.0), 1.0))))
                scores[track[a]][track[b_]] += w
                scores[track[b_]][track[a]] += w
    return scores


def top_neighbours(scores, count):
    """Best-scoring views first, positive scores only, ties by lower index."""
    out = []
    for i, row in enumerate(scores):
        cands = sorted(((j, s) for j, s in enumerate(row) if j != i and s > 0.0),
                       key=lambda js: (-js[1], js[0]))
        out.append(cands[:count])
    return out


def gt_cloud(cameras, depths, colors, neighbours, voxel):
    """Points on the visible surfaces: every CLOUD_STRIDE-th pixel of every
    view's GT depth, one per voxel, kept when another view sees it too
    (what multi-view stereo can reconstruct), coloured from its image."""
    seen = set()
    points, point_colors = [], []
    inv = 1.0 / voxel
    for v, (camera, depth) in enumerate(zip(cameras, depths)):
        w, h = camera.width, camera.height
        # Best neighbours first: most points are confirmed by the first.
        ranked = [j for j, _ in neighbours[v]]
        others = ranked + [j for j in range(len(cameras)) if j != v and j not in ranked]
        for row in range(0, h, CLOUD_STRIDE):
            for col in range(0, w, CLOUD_STRIDE):
                d = depth[row * w + col]
                if d <= 0.0:
                    continue
                p = camera.backproject(col, row, d)
                key = (math.floor(p[0] * inv), math.floor(p[1] * inv), math.floor(p[2] * inv))
                if key in seen:
                    continue
                if not any(visible_in(cameras[u], depths[u], p) for u in others):
                    continue
                seen.add(key)
                points.append(p)
                q = 3 * (row * w + col)
                point_colors.append(tuple(colors[v][q:q + 3]))
    return points, point_colors


def write_colmap(sparse_dir, cameras, points, names):
    """COLMAP text model: one PINHOLE camera (principal point +0.5, COLMAP's
    pixel-centre convention), every image with its observations, every point
    with its track (formats.md)."""
    os.makedirs(sparse_dir, exist_ok=True)
    c0 = cameras[0]
    write_atomic(os.path.join(sparse_dir, "cameras.txt"), (
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        f"1 PINHOLE {c0.width} {c0.height} {fmt(c0.focal)} {fmt(c0.focal)} "
        f"{fmt(c0.cx + 0.5)} {fmt(c0.cy + 0.5)}\n").encode())
    observations = [[] for _ in cameras]
    tracks = []
    for pid, (p, _, track) in enumerate(points, start=1):
        entry = []
        for v in track:
            col, row, _ = cameras[v].project(p)
            entry.append((v + 1, len(observations[v])))
            observations[v].append((col + 0.5, row + 0.5, pid))
        tracks.append(entry)
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)"]
    for v, camera in enumerate(cameras):
        q = quaternion_from_rotation(camera.cam_from_world_rot)
        t = camera.translation
        lines.append(f"{v + 1} " + " ".join(fmt(x) for x in (*q, *t)) + f" 1 {names[v]}")
        lines.append(" ".join(f"{x:.3f} {y:.3f} {pid}" for x, y, pid in observations[v]))
    write_atomic(os.path.join(sparse_dir, "images.txt"), ("\n".join(lines) + "\n").encode())
    lines = ["# 3D point list with one line of data per point:",
             "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"]
    for pid, ((p, rgb, _), track) in enumerate(zip(points, tracks), start=1):
        lines.append(f"{pid} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {rgb[0]} {rgb[1]} {rgb[2]} 0.0 "
                     + " ".join(f"{i} {k}" for i, k in track))
    write_atomic(os.path.join(sparse_dir, "points3D.txt"), ("\n".join(lines) + "\n").encode())


# --------------------------------------------------------------------------


def parse_args():
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
    p = argparse.ArgumentParser(
        prog="blender -b --factory-startup -noaudio --python-exit-code 1 --python render_scene.py --",
        description="Render one held-out scene (MVSNet folder + COLMAP sparse model + gt.ply).")
    p.add_argument("--scene", required=True, choices=sorted(SCENES), help="scene kind")
    p.add_argument("--seed", type=int, default=1, help="fixes layout, camera jitter and render noise")
    p.add_argument("--out", required=True, help="scene folder to write (created; must be empty or absent)")
    p.add_argument("--views", type=int, default=14, help="camera views (default 14)")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--samples", type=int, default=24, help="Cycles samples per pixel (default 24)")
    p.add_argument("--threads", type=int, default=2, help="Cycles render threads (default 2)")
    args = p.parse_args(argv)
    if args.views < 3:
        p.error("--views must be at least 3")
    if args.width < 16 or args.height < 16:
        p.error("--width and --height must be at least 16")
    if args.samples < 1 or args.threads < 1:
        p.error("--samples and --threads must be positive")
    if os.path.exists(args.out) and os.listdir(args.out):
        p.error(f"--out {args.out} exists and is not empty; remove it to re-render")
    return args


def main():
    args = parse_args()
    started = time.time()
    out = os.path.abspath(args.out)
    for sub_dir in ("images", "cams", "depths"):
        os.makedirs(os.path.join(out, sub_dir), exist_ok=True)
    tmp_dir = os.path.join(out, ".depth-tmp")
    os.makedirs(tmp_dir, exist_ok=True)

    scene = reset_scene()
    depth_node = configure_render(scene, args)
    rng = random.Random(f"{args.scene}/{args.seed}")
    builder = Builder(rng)
    poses, lens_mm, exposure = SCENES[args.scene](builder, args.views)

    cam_data = bpy.data.cameras.new("camera")
    cam_data.sensor_fit = "HORIZONTAL"
    cam_data.sensor_width = 36.0
    cam_data.lens = lens_mm
    cam_data.clip_start = 0.01
    cam_data.clip_end = 1000.0
    cam_ob = bpy.data.objects.new("camera", cam_data)
    scene.collection.objects.link(cam_ob)
    scene.camera = cam_ob
    # The focal length in pixels of what Cycles renders (lens is stored as float32).
    focal_px = cam_data.lens / cam_data.sensor_width * args.width

    cameras, depths, colors, names, per_view = [], [], [], [], []
    for v, (eye, target, roll) in enumerate(poses):
        cam_ob.matrix_world = look_at_matrix(eye, target, roll)
        bpy.context.view_layer.update()
        m = cam_ob.matrix_world
        camera = Camera([[m[i][j] for j in range(4)] for i in range(3)], focal_px, args.width, args.height)
        name = f"{v:08d}.png"
        image_path = os.path.join(out, "images", name)
        view_exposure = exposure + rng.uniform(-0.1, 0.1)
        t0, c0 = time.time(), time.process_time()
        render_color(scene, image_path, args.samples, args.seed * 1000 + v, view_exposure)
        t1, c1 = time.time(), time.process_time()
        depth = render_depth(scene, depth_node, tmp_dir, args.width, args.height)
        t2, c2 = time.time(), time.process_time()
        valid = [d for d in depth if d > 0.0]
        if len(valid) < 0.05 * len(depth):
            raise RuntimeError(f"view {v} sees almost nothing ({len(valid)} of {len(depth)} pixels "
                               f"hit a surface): the camera path of scene `{args.scene}` is wrong")
        write_pfm(os.path.join(out, "depths", f"{v:08d}.pfm"), depth, args.width, args.height)
        cameras.append(camera)
        depths.append(depth)
        colors.append(read_rgb(image_path, args.width, args.height))
        names.append(name)
        per_view.append({"view": v, "image": f"images/{name}", "exposure": round(view_exposure, 4),
                         "color_secs": round(t1 - t0, 2), "color_cpu_secs": round(c1 - c0, 2),
                         "depth_secs": round(t2 - t1, 2), "depth_cpu_secs": round(c2 - c1, 2),
                         "depth_min": min(valid), "depth_max": max(valid),
                         "valid_fraction": round(len(valid) / len(depth), 4)})
        print(f"[{args.scene}] view {v + 1}/{len(poses)}: colour {t1 - t0:.1f} s "
              f"({c1 - c0:.1f} CPU-s), depth {t2 - t1:.1f} s", flush=True)
    shutil.rmtree(tmp_dir)
    render_secs = time.time() - started

    points = sparse_points(rng, cameras, depths, colors)
    scores = pair_scores(cameras, points)
    neighbours = top_neighbours(scores, PAIR_NEIGHBOURS)
    lonely = [v for v, n in enumerate(neighbours) if not n]
    if lonely:
        raise RuntimeError(f"views {lonely} share no surface with any other view: "
                           f"the camera path of scene `{args.scene}` is wrong")
    lines = [str(len(cameras))]
    for v, n in enumerate(neighbours):
        lines += [str(v), f"{len(n)} " + " ".join(f"{j} {s:.4f}" for j, s in n)]
    write_atomic(os.path.join(out, "pair.txt"), ("\n".join(lines) + "\n").encode())
    for v, camera in enumerate(cameras):
        lo, hi = per_view[v]["depth_min"], per_view[v]["depth_max"]
        write_cam(os.path.join(out, "cams", f"{v:08d}_cam.txt"), camera,
                  lo * (1.0 - DEPTH_MARGIN), hi * (1.0 + DEPTH_MARGIN))
    write_colmap(os.path.join(out, "sparse"), cameras, points, names)

    all_depths = sorted(d for depth in depths for d in depth[::7] if d > 0.0)
    median_depth = all_depths[len(all_depths) // 2]
    voxel = CLOUD_VOXEL_OF_MEDIAN_DEPTH * median_depth
    cloud, cloud_colors = gt_cloud(cameras, depths, colors, neighbours, voxel)
    write_ply(os.path.join(out, "gt.ply"), cloud, cloud_colors)

    tau = 0.01 * median_depth
    manifest = {
        "scene": args.scene,
        "description": SCENES[args.scene].__doc__.strip(),
        "seed": args.seed,
        "views": len(cameras),
        "width": args.width,
        "height": args.height,
        "renderer": f"Blender {bpy.app.version_string} Cycles (CPU)",
        "samples": args.samples,
        "threads": args.threads,
        "filter_width_px": 1.5,
        "denoiser": "off",
        "view_transform": "Filmic, look Medium High Contrast",
        "lens_mm": lens_mm,
        "sensor_width_mm": 36.0,
        "focal_px": focal_px,
        "render_secs": round(render_secs, 1),
        "total_secs": round(time.time() - started, 1),
        "total_cpu_secs": round(time.process_time(), 1),
        "median_depth": median_depth,
        "eval": {"tau": tau, "spacing": tau / 2.0, "max_dist": 20.0 * tau},
        "sparse_points": len(points),
        "gt_points": len(cloud),
        "gt_voxel": voxel,
        "depth": "depths/{id:08}.pfm: planar z-depth along the optical axis, 0 = no surface (sky)",
        "per_view": per_view,
    }
    write_atomic(os.path.join(out, "manifest.json"), (json.dumps(manifest, indent=2) + "\n").encode())
    print(f"[{args.scene}] wrote {out}: {len(cameras)} views, {len(points)} sparse points, "
          f"{len(cloud)} GT points; {render_secs:.0f} s rendering, {time.time() - started:.0f} s in all",
          flush=True)


main()
