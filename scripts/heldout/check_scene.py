"""Check a rendered held-out scene folder (scripts/heldout/render_scene.py).

Independently of the renderer's code, with the Python standard library only:
- layout: every view has its image, cam.txt and GT depth, all of one size,
  and pair.txt gives every view a neighbour;
- depth: each view's GT depth back-projected and reprojected into its best
  neighbour agrees with that neighbour's depth (median relative error on
  co-visible pixels < 1e-4), and the cam.txt depth range covers it;
- images: the grey levels of those co-visible pixels match the neighbour's
  image best where the GT depth sends them, not shifted by up to 2 pixels
  (the images are registered with the cameras and depths);
- gt.ply: its points project onto the GT depth of at least two views;
- COLMAP: cameras.txt and images.txt hold the cam.txt cameras (principal
  point +0.5), and every observation is the projection of its 3D point.

    python3 scripts/heldout/check_scene.py data/heldout/table [more scene folders]

Exit status 0 when every check passes, 1 otherwise.
"""

import json
import math
import os
import random
import struct
import sys
import zlib
from array import array

# Pass thresholds.
MAX_MEDIAN_REL_ERROR = 1e-4  # a principal point half a pixel off gives ~5e-4
MIN_COVISIBLE_SHARE = 0.05  # of the reference pixels with depth
MIN_CLOUD_TWO_VIEW_SHARE = 0.99
MAX_OBSERVATION_ERROR_PX = 0.01
# Image registration: the mean grey difference of co-visible pixels between
# a view and its best neighbour, over shifts of the neighbour's pixel by up
# to this many pixels, must be smallest without a shift. Differences are
# capped (occlusion edges, highlights) at PHOTO_CAP grey levels.
PHOTO_SHIFT_PX = 2
PHOTO_CAP = 30.0
# Two depths of one surface agree within this (occlusions differ by more).
COVISIBLE_TOLERANCE = 0.01
CLOUD_TOLERANCE = 0.005
CLOUD_SAMPLES = 20000
STRIDE = 2


class CheckError(Exception):
    pass


def read_cam(path):
    lines = [l.split() for l in open(path) if l.strip()]
    if lines[0] != ["extrinsic"] or lines[5] != ["intrinsic"]:
        raise CheckError(f"{path}: not an MVSNet cam.txt (expected `extrinsic` and `intrinsic` lines)")
    ext = [[float(x) for x in l] for l in lines[1:5]]
    k = [[float(x) for x in l] for l in lines[6:9]]
    depth_line = [float(x) for x in lines[9]]
    if len(depth_line) != 4:
        raise CheckError(f"{path}: depth line should be `DEPTH_MIN DEPTH_INTERVAL DEPTH_NUM DEPTH_MAX`")
    return {"R": [row[:3] for row in ext[:3]], "t": [row[3] for row in ext[:3]],
            "fx": k[0][0], "fy": k[1][1], "cx": k[0][2], "cy": k[1][2], "skew": k[0][1],
            "depth_min": depth_line[0], "depth_max": depth_line[3],
            "depth_line": depth_line}


def read_pfm(path):
    with open(path, "rb") as f:
        data = f.read()
    parts = data.split(maxsplit=4)
    if parts[0] != b"Pf":
        raise CheckError(f"{path}: expected a 1-channel PFM (`Pf`), found {parts[0]!r}")
    w, h, s = int(parts[1]), int(parts[2]), float(parts[3])
    # The header is three lines; the data is the last w*h*4 bytes.
    body = data[len(data) - 4 * w * h:]
    vals = array("f")
    vals.frombytes(body)
    if (s < 0) != (sys.byteorder == "little"):
        vals.byteswap()
    # Rows are stored bottom-to-top.
    top_first = array("f")
    for row in range(h - 1, -1, -1):
        top_first.extend(vals[row * w:(row + 1) * w])
    return w, h, top_first


def png_size(path):
    with open(path, "rb") as f:
        head = f.read(24)
    if head[:8] != b"\x89PNG\r\n\x1a\n":
        raise CheckError(f"{path}: not a PNG file")
    return struct.unpack(">II", head[16:24])


def read_png_grey(path):
    """An 8-bit RGB PNG (as Blender writes it) as grey levels, top row first."""
    with open(path, "rb") as f:
        data = f.read()
    pos, idat, header = 8, [], None
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + length]
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        pos += 12 + length
    w, h, depth, color, _, _, interlace = header
    if (depth, color, interlace) != (8, 2, 0):
        raise CheckError(f"{path}: expected an 8-bit RGB non-interlaced PNG")
    raw = zlib.decompress(b"".join(idat))
    stride = 3 * w
    prev = bytearray(stride)
    grey = array("f", bytes(4 * w * h))
    for row in range(h):
        start = row * (stride + 1)
        kind = raw[start]
        line = bytearray(raw[start + 1:start + 1 + stride])
        if kind == 1:
            for i in range(3, stride):
                line[i] = (line[i] + line[i - 3]) & 255
        elif kind == 2:
            for i in range(stride):
                line[i] = (line[i] + prev[i]) & 255
        elif kind == 3:
            for i in range(stride):
                left = line[i - 3] if i >= 3 else 0
                line[i] = (line[i] + ((left + prev[i]) >> 1)) & 255
        elif kind == 4:
            for i in range(stride):
                a = line[i - 3] if i >= 3 else 0
                b, c = prev[i], prev[i - 3] if i >= 3 else 0
                pa, pb, pc = abs(b - c), abs(a - c), abs(a + b - 2 * c)
                pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                line[i] = (line[i] + pred) & 255
        for col in range(w):
            grey[row * w + col] = (line[3 * col] + line[3 * col + 1] + line[3 * col + 2]) / 3.0
        prev = line
    return grey


def read_pair(path):
    tokens = open(path).read().split()
    n = int(tokens[0])
    pos, out = 1, {}
    for _ in range(n):
        ref, k = int(tokens[pos]), int(tokens[pos + 1])
        out[ref] = [(int(tokens[pos + 2 + 2 * i]), float(tokens[pos + 3 + 2 * i])) for i in range(k)]
        pos += 2 + 2 * k
    if pos != len(tokens):
        raise CheckError(f"{path}: {len(tokens) - pos} numbers after the last entry")
    return out


def read_ply(path):
    with open(path, "rb") as f:
        data = f.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode().splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise CheckError(f"{path}: not a binary little-endian PLY")
    count = next(int(l.split()[2]) for l in header if l.startswith("element vertex"))
    props = [l.split()[1:] for l in header if l.startswith("property")]
    if props != [["float", "x"], ["float", "y"], ["float", "z"],
                 ["uchar", "red"], ["uchar", "green"], ["uchar", "blue"]]:
        raise CheckError(f"{path}: unexpected vertex properties {props}")
    record = struct.Struct("<fffBBB")
    if len(data) - end != count * record.size:
        raise CheckError(f"{path}: {count} vertices need {count * record.size} bytes, found {len(data) - end}")
    return [record.unpack_from(data, end + i * record.size) for i in range(count)]


def project(cam, p):
    r, t = cam["R"], cam["t"]
    x = r[0][0] * p[0] + r[0][1] * p[1] + r[0][2] * p[2] + t[0]
    y = r[1][0] * p[0] + r[1][1] * p[1] + r[1][2] * p[2] + t[1]
    z = r[2][0] * p[0] + r[2][1] * p[1] + r[2][2] * p[2] + t[2]
    if z <= 0.0:
        return None
    return cam["fx"] * x / z + cam["cx"], cam["fy"] * y / z + cam["cy"], z


def backproject(cam, col, row, d):
    x = (col - cam["cx"]) / cam["fx"] * d
    y = (row - cam["cy"]) / cam["fy"] * d
    q = (x - cam["t"][0], y - cam["t"][1], d - cam["t"][2])
    r = cam["R"]  # world = R^T (cam - t)
    return (r[0][0] * q[0] + r[1][0] * q[1] + r[2][0] * q[2],
            r[0][1] * q[0] + r[1][1] * q[1] + r[2][1] * q[2],
            r[0][2] * q[0] + r[1][2] * q[1] + r[2][2] * q[2])


def bilinear(depth, w, h, col, row):
    """Depth at a sub-pixel position where the four pixels around it are one
    surface (agree within 1 %); None elsewhere."""
    if not (0.0 <= col < w - 1 and 0.0 <= row < h - 1):
        return None
    c0, r0 = int(col), int(row)
    fc, fr = col - c0, row - r0
    i = r0 * w + c0
    a, b, c, d = depth[i], depth[i + 1], depth[i + w], depth[i + w + 1]
    lo = min(a, b, c, d)
    if lo <= 0.0 or max(a, b, c, d) > lo * 1.01:
        return None
    return (a * (1 - fc) + b * fc) * (1 - fr) + (c * (1 - fc) + d * fc) * fr


def quat_to_rot(qw, qx, qy, qz):
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw / n, qx / n, qy / n, qz / n
    return [[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
            [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
            [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)]]


def median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2] if xs else float("nan")


def check(scene_dir):
    """Run every check on one scene; returns a list of failure messages."""
    failures = []
    fail = failures.append
    pair = read_pair(os.path.join(scene_dir, "pair.txt"))
    ids = sorted(pair)
    if ids != list(range(len(ids))):
        fail(f"pair.txt: views are {ids}, expected 0..{len(ids) - 1}")
    cams, depths = {}, {}
    size = None
    for v in ids:
        cams[v] = read_cam(os.path.join(scene_dir, "cams", f"{v:08d}_cam.txt"))
        image_size = png_size(os.path.join(scene_dir, "images", f"{v:08d}.png"))
        w, h, depth = read_pfm(os.path.join(scene_dir, "depths", f"{v:08d}.pfm"))
        depths[v] = depth
        if (w, h) != image_size:
            fail(f"view {v}: depth is {w}x{h}, image {image_size[0]}x{image_size[1]}")
        size = size or (w, h)
        if (w, h) != size:
            fail(f"view {v}: size {w}x{h} differs from view 0's {size[0]}x{size[1]}")
        if not pair[v]:
            fail(f"pair.txt: view {v} has no neighbour")
        valid = [d for d in depth if d > 0.0]
        lo, hi = cams[v]["depth_min"], cams[v]["depth_max"]
        if not valid:
            fail(f"view {v}: GT depth has no valid pixel")
        elif not (lo <= min(valid) and max(valid) <= hi):
            fail(f"view {v}: GT depth {min(valid):.4f}..{max(valid):.4f} outside cam.txt range {lo:.4f}..{hi:.4f}")
    w, h = size

    # Depth consistency with the best neighbour, and colour consistency of
    # the co-visible pixels (grey levels at the nearest pixel).
    greys = {v: read_png_grey(os.path.join(scene_dir, "images", f"{v:08d}.png")) for v in ids}
    for v in ids:
        if not pair[v]:
            continue  # reported above
        n = pair[v][0][0]
        errors, total, landed = [], 0, []
        for row in range(0, h, STRIDE):
            for col in range(0, w, STRIDE):
                d = depths[v][row * w + col]
                if d <= 0.0:
                    continue
                total += 1
                proj = project(cams[n], backproject(cams[v], col, row, d))
                if proj is None:
                    continue
                dn = bilinear(depths[n], w, h, proj[0], proj[1])
                if dn is None:
                    continue
                rel = abs(dn - proj[2]) / proj[2]
                if rel < COVISIBLE_TOLERANCE:
                    errors.append(rel)
                    c, r = round(proj[0]), round(proj[1])
                    if (PHOTO_SHIFT_PX <= c < w - PHOTO_SHIFT_PX
                            and PHOTO_SHIFT_PX <= r < h - PHOTO_SHIFT_PX and row % 4 == 0 and col % 4 == 0):
                        landed.append((greys[v][row * w + col], r * w + c))
        med = median(errors)
        share = len(errors) / max(total, 1)
        shifts = {}
        for dy in range(-PHOTO_SHIFT_PX, PHOTO_SHIFT_PX + 1):
            for dx in range(-PHOTO_SHIFT_PX, PHOTO_SHIFT_PX + 1):
                grey_n, off = greys[n], dy * w + dx
                total_diff = sum(min(abs(grey_n[i + off] - g), PHOTO_CAP) for g, i in landed)
                shifts[(dx, dy)] = total_diff / max(len(landed), 1)
        best = min(shifts, key=shifts.get)
        ring = [d for (dx, dy), d in shifts.items() if max(abs(dx), abs(dy)) == PHOTO_SHIFT_PX]
        print(f"  view {v:2d} -> {n:2d}: {share:6.1%} co-visible, median relative depth error {med:.2e}, "
              f"grey difference {shifts[(0, 0)]:.2f} (shifted {PHOTO_SHIFT_PX} px: {sum(ring) / len(ring):.2f})")
        if best != (0, 0):
            fail(f"view {v}: its image matches view {n}'s best shifted by {best} px, not where the GT depth "
                 f"sends its pixels (grey difference {shifts[best]:.2f} there, {shifts[(0, 0)]:.2f} unshifted)")
        if not med < MAX_MEDIAN_REL_ERROR:
            fail(f"view {v}: median relative depth error {med:.2e} against view {n} (limit {MAX_MEDIAN_REL_ERROR:.0e})")
        if share < MIN_COVISIBLE_SHARE:
            fail(f"view {v}: only {share:.1%} of its pixels are co-visible in its best neighbour {n}")

    # gt.ply on the depth maps.
    cloud = read_ply(os.path.join(scene_dir, "gt.ply"))
    sample = random.Random(0).sample(cloud, min(CLOUD_SAMPLES, len(cloud)))
    two_view, rel_errors = 0, []
    for x, y, z, *_ in sample:
        agree = 0
        for v in ids:
            proj = project(cams[v], (x, y, z))
            if proj is None:
                continue
            col, row = round(proj[0]), round(proj[1])
            if not (0 <= col < w and 0 <= row < h):
                continue
            d = bilinear(depths[v], w, h, proj[0], proj[1])
            if d is None:
                d = depths[v][row * w + col]
            if d > 0.0 and abs(d - proj[2]) <= CLOUD_TOLERANCE * proj[2]:
                agree += 1
                rel_errors.append(abs(d - proj[2]) / proj[2])
        two_view += agree >= 2
    share = two_view / max(len(sample), 1)
    print(f"  gt.ply: {len(cloud)} points; of {len(sample)} sampled, {share:.2%} lie on the GT depth "
          f"of >= 2 views (median relative error {median(rel_errors):.2e})")
    if share < MIN_CLOUD_TWO_VIEW_SHARE:
        fail(f"gt.ply: only {share:.2%} of the points lie on the depth of two views")

    # COLMAP model against the cam.txt cameras.
    sparse = os.path.join(scene_dir, "sparse")
    cam_lines = [l.split() for l in open(os.path.join(sparse, "cameras.txt")) if l.strip() and l[0] != "#"]
    colmap_cams = {int(t[0]): (t[1], [float(x) for x in t[4:]]) for t in cam_lines}
    image_lines = [l.rstrip("\n") for l in open(os.path.join(sparse, "images.txt")) if not l.startswith("#")]
    images = {}
    for header, obs in zip(image_lines[0::2], image_lines[1::2]):
        t = header.split()
        o = obs.split()
        images[int(t[0])] = {"q": [float(x) for x in t[1:5]], "t": [float(x) for x in t[5:8]],
                             "camera": int(t[8]), "name": t[9],
                             "obs": [(float(o[i]), float(o[i + 1]), int(o[i + 2])) for i in range(0, len(o), 3)]}
    points = {}
    for l in open(os.path.join(sparse, "points3D.txt")):
        if l.startswith("#") or not l.strip():
            continue
        t = l.split()
        points[int(t[0])] = ([float(x) for x in t[1:4]],
                             [(int(t[i]), int(t[i + 1])) for i in range(8, len(t), 2)])
    pose_error, obs_error, track_errors = 0.0, 0.0, 0
    for v in ids:
        image = images.get(v + 1)
        if image is None or image["name"] != f"{v:08d}.png":
            fail(f"images.txt: no image {v + 1} named {v:08d}.png")
            continue
        model, params = colmap_cams[image["camera"]]
        cam = cams[v]
        if model != "PINHOLE" or max(abs(params[0] - cam["fx"]), abs(params[1] - cam["fy"]),
                                     abs(params[2] - (cam["cx"] + 0.5)), abs(params[3] - (cam["cy"] + 0.5))) > 1e-6:
            fail(f"cameras.txt: camera {image['camera']} {model} {params} is not view {v}'s cam.txt K (cx, cy + 0.5)")
        r = quat_to_rot(*image["q"])
        pose_error = max(pose_error, max(abs(r[i][j] - cam["R"][i][j]) for i in range(3) for j in range(3)),
                         max(abs(image["t"][i] - cam["t"][i]) for i in range(3)))
        for k, (x, y, pid) in enumerate(image["obs"]):
            xyz, track = points[pid]
            if (v + 1, k) not in track:
                track_errors += 1
            proj = project(cam, xyz)
            obs_error = max(obs_error, abs(proj[0] + 0.5 - x), abs(proj[1] + 0.5 - y))
    print(f"  COLMAP: {len(points)} points; largest pose difference to cam.txt {pose_error:.1e}, "
          f"largest observation error {obs_error:.4f} px")
    if pose_error > 1e-6:
        fail(f"images.txt poses differ from cam.txt by up to {pose_error:.1e}")
    if obs_error > MAX_OBSERVATION_ERROR_PX:
        fail(f"images.txt observations are up to {obs_error:.3f} px off their 3D points' projections")
    if track_errors:
        fail(f"{track_errors} observations are missing from their points' tracks")

    manifest = json.load(open(os.path.join(scene_dir, "manifest.json")))
    if manifest["views"] != len(ids) or (manifest["width"], manifest["height"]) != (w, h):
        fail("manifest.json: views or size differ from the folder")
    return failures


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__.strip().split("\n\n")[2])
    failed = False
    for scene_dir in sys.argv[1:]:
        print(f"{scene_dir}:")
        try:
            failures = check(scene_dir)
        except (OSError, CheckError, ValueError, KeyError, IndexError) as e:
            failures = [f"cannot read the scene: {e}"]
        for f in failures:
            print(f"  FAIL {f}")
        print(f"  {'ok' if not failures else f'{len(failures)} check(s) failed'}")
        failed |= bool(failures)
    sys.exit(1 if failed else 0)


main()
