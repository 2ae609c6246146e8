#!/usr/bin/env bash
# Classical CPU multi-view-stereo baseline: OpenMVS (InterfaceCOLMAP +
# DensifyPointCloud, default settings) on held-out Blender scenes, scored
# the way the held-out set is scored (docs/heldout.md).
#
#   OPENMVS_BIN=/path/to/openMVS/bin scripts/heldout/openmvs.sh data/heldout/object [data/heldout/table ...]
#
# For each scene folder (sparse/ COLMAP text model, images/, depths/, gt.ply,
# manifest.json) it
#   1. builds a COLMAP layout under $OPENMVS_WORK/<scene> (symlinks to
#      images/ and sparse/; the scene folder itself is never written to),
#   2. runs InterfaceCOLMAP and DensifyPointCloud (--max-threads
#      $OPENMVS_THREADS, default 2; nice 19: OpenMVS resets its own niceness
#      to 10 unless given --process-priority -3, so that is passed), each timed with
#      /usr/bin/time -v (wall, CPU = user + sys, peak RSS),
#   3. converts the per-view depth maps OpenMVS keeps (depthNNNN.dmap, the
#      final geometric-consistent, post-processed maps) to PFM with the
#      MVSNet naming: $OPENMVS_OUT/<scene>/depth/XXXXXXXX.pfm (0 = no depth),
#      and copies the dense cloud (scene_dense.ply as OpenMVS wrote it,
#      world frame) to $OPENMVS_OUT/<scene>/openmvs_dense.ply,
#   4. scores the depth (embedded Python scorer) vs depths/XXXXXXXX.pfm:
#      completeness; within 1/2/5 % and abs-rel over pixels with both depths;
#      within 1 % over all pixels with valid GT, missing = wrong; pooled over
#      all views. The pixel rules are those documented in
#      nodes/src/eval/depth.rs (eval.depth): GT valid = finite > 0,
#      prediction present = finite > 0 (NaN / inf / negative = missing), and a
#      smaller map's pixel (col, row) is compared with the GT pixel nearest to
#      (col * s, row * s), s = W_gt / W_dmap. (The depth stays in Python: no
#      node reads predicted depth from files.)
#   5. scores the dense cloud with the project's own cloud scorer, so OpenMVS
#      and the network are scored by the same code with the settings of
#      graphs/eval-heldout.toml's eval.pointcloud node (decimation = "voxel",
#      outliers = "clamp", tau / spacing / max_dist from manifest.json eval):
#        $MVSFLOW eval --pred $OPENMVS_OUT/<scene>/openmvs_dense.ply --gt <scene>/gt.ply
#          --tau T --spacing S --decimation voxel --max-dist D --clamp
#          --json $OPENMVS_OUT/<scene>/cloud.json
#   6. writes $OPENMVS_OUT/<scene>/metrics.json (depth, timings, and the
#      cloud P / R / F and point counts taken from cloud.json), plus a summary
#      table $OPENMVS_OUT/summary.md over the scenes of this call.
#
# Environment: OPENMVS_BIN (folder holding InterfaceCOLMAP and
# DensifyPointCloud; required unless OPENMVS_SKIP_RUN=1), OPENMVS_OUT
# (default $OPENMVS_WORK/out), OPENMVS_WORK (default /tmp/openmvs-work),
# OPENMVS_THREADS (default 2), OPENMVS_DENSIFY_ARGS (extra DensifyPointCloud
# options, default none), OPENMVS_SKIP_RUN=1 (skip steps 1-2: reuse the
# OpenMVS outputs already in $OPENMVS_WORK/<scene> — scene_dense.ply,
# depth*.dmap, time_*.txt if present — and only convert and score), MVSFLOW
# (the mvsflow binary; default: mvsflow on PATH, else target/release/mvsflow
# under the repository root, else $CARGO_TARGET_DIR/release/mvsflow; build it
# with cargo build --release).
# Needs python3 with numpy, and /usr/bin/time (unless OPENMVS_SKIP_RUN=1).
#
# Building OpenMVS v2.3.0 (CPU only) on Debian 12:
#   apt-get install -y cmake build-essential libboost-iostreams-dev \
#     libboost-program-options-dev libboost-system-dev libboost-serialization-dev \
#     libopencv-dev libcgal-dev libeigen3-dev libpng-dev libjpeg-dev libtiff-dev zlib1g-dev
#   # sources: github.com/cdcseacave/openMVS (tag v2.3.0) and github.com/cdcseacave/VCG
#   cmake openMVS -DCMAKE_BUILD_TYPE=Release -DVCG_ROOT=/path/to/VCG \
#     -DOpenMVS_USE_CUDA=OFF -DOpenMVS_USE_PYTHON=OFF -DOpenMVS_USE_OPENGL=OFF \
#     -DOpenMVS_USE_BREAKPAD=OFF -DOpenMVS_USE_CERES=OFF -DOpenMVS_ENABLE_TESTS=OFF
#   make -j2 InterfaceCOLMAP DensifyPointCloud     # binaries land in bin/

set -euo pipefail

die() { echo "error: $*" >&2; exit 1; }

[ $# -ge 1 ] || die "usage: OPENMVS_BIN=/path/to/bin $0 SCENE_DIR [SCENE_DIR ...]"
SKIP_RUN=${OPENMVS_SKIP_RUN:-0}
case "$SKIP_RUN" in 0|1) ;; *) die "OPENMVS_SKIP_RUN must be 0 or 1 (got '$SKIP_RUN')" ;; esac
if [ "$SKIP_RUN" = 0 ]; then
    [ -n "${OPENMVS_BIN:-}" ] || die "OPENMVS_BIN is not set: point it at the folder holding the OpenMVS binaries (InterfaceCOLMAP, DensifyPointCloud), e.g. OPENMVS_BIN=/tmp/openmvs-work/build/bin"
    for exe in InterfaceCOLMAP DensifyPointCloud; do
        [ -x "$OPENMVS_BIN/$exe" ] || die "OpenMVS binary $OPENMVS_BIN/$exe is missing or not executable (build OpenMVS first; see the header of $0)"
    done
    [ -x /usr/bin/time ] || die "/usr/bin/time is missing (apt-get install time)"
    BIN=$(cd "$OPENMVS_BIN" && pwd)
fi
python3 -c 'import numpy' 2>/dev/null || die "python3 with numpy is needed (pip install numpy)"

# the project's cloud scorer (mvsflow eval), as the held-out pipeline scores the network's cloud
REPO_ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
if [ -n "${MVSFLOW:-}" ]; then
    MVSFLOW_BIN=$(command -v "$MVSFLOW" 2>/dev/null) || die "MVSFLOW=$MVSFLOW is not an executable (build it with cargo build --release, or point MVSFLOW at a built mvsflow)"
elif MVSFLOW_BIN=$(command -v mvsflow 2>/dev/null); then
    :
elif [ -x "$REPO_ROOT/target/release/mvsflow" ]; then
    MVSFLOW_BIN="$REPO_ROOT/target/release/mvsflow"
elif [ -n "${CARGO_TARGET_DIR:-}" ] && [ -x "$CARGO_TARGET_DIR/release/mvsflow" ]; then
    MVSFLOW_BIN="$CARGO_TARGET_DIR/release/mvsflow"
else
    die "no mvsflow binary (looked for MVSFLOW, mvsflow on PATH, $REPO_ROOT/target/release/mvsflow${CARGO_TARGET_DIR:+, $CARGO_TARGET_DIR/release/mvsflow}): run cargo build --release in $REPO_ROOT, or set MVSFLOW=/path/to/mvsflow"
fi
MVSFLOW_BIN=$(cd "$(dirname "$MVSFLOW_BIN")" && pwd)/$(basename "$MVSFLOW_BIN")   # absolute: the loop cd's
"$MVSFLOW_BIN" eval --help > /dev/null 2>&1 || die "$MVSFLOW_BIN has no working 'eval' subcommand (rebuild with cargo build --release)"

WORK_ROOT=$(mkdir -p "${OPENMVS_WORK:-/tmp/openmvs-work}" && cd "${OPENMVS_WORK:-/tmp/openmvs-work}" && pwd)
OUT_ROOT=$(mkdir -p "${OPENMVS_OUT:-$WORK_ROOT/out}" && cd "${OPENMVS_OUT:-$WORK_ROOT/out}" && pwd)
THREADS=${OPENMVS_THREADS:-2}
SCORER="$WORK_ROOT/score.py"

# ---------------------------------------------------------------- the scorer
cat > "$SCORER" <<'PYEOF'
#!/usr/bin/env python3
"""OpenMVS .dmap -> MVSNet PFM and the held-out depth metrics (stage
`convert`); then (stage `cloud`) the cloud
metrics of `mvsflow eval` (cloud.json) merged into metrics.json.

Depth pixel rules = nodes/src/eval/depth.rs (eval.depth): GT valid = finite
> 0; prediction present = finite > 0; a smaller map's pixel (col, row) is
compared with the GT pixel nearest to (col * s, row * s)."""
import argparse, json, os, re, struct, sys
import numpy as np


def read_pfm(path):
    with open(path, "rb") as f:
        kind = f.readline().strip()
        if kind not in (b"Pf", b"PF"):
            raise ValueError(f"{path}: not a PFM")
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        data = np.frombuffer(f.read(), dtype="<f4" if scale < 0 else ">f4")
    ch = 3 if kind == b"PF" else 1
    img = data[: w * h * ch].reshape(h, w, ch) if ch == 3 else data[: w * h].reshape(h, w)
    return np.flipud(img).astype(np.float32)


def write_pfm(path, depth):
    depth = np.ascontiguousarray(np.flipud(depth.astype("<f4")))
    h, w = depth.shape
    with open(path, "wb") as f:
        f.write(f"Pf\n{w} {h}\n-1\n".encode())
        f.write(depth.tobytes())


def read_dmap(path):
    """OpenMVS depth data (libs/MVS/DepthMap.cpp ExportDepthDataRaw)."""
    with open(path, "rb") as f:
        buf = f.read()
    name, typ, _pad, iw, ih, dw, dh, dmin, dmax = struct.unpack_from("<HBBIIIIff", buf, 0)
    if name != struct.unpack("<H", b"DR")[0]:
        raise ValueError(f"{path}: bad magic")
    o = 28
    (n,) = struct.unpack_from("<H", buf, o); o += 2
    image = buf[o:o + n].decode(); o += n
    (nids,) = struct.unpack_from("<I", buf, o); o += 4
    ids = list(struct.unpack_from(f"<{nids}I", buf, o)); o += 4 * nids
    K = np.frombuffer(buf, "<f8", 9, o).reshape(3, 3); o += 72
    R = np.frombuffer(buf, "<f8", 9, o).reshape(3, 3); o += 72
    C = np.frombuffer(buf, "<f8", 3, o); o += 24
    depth = np.frombuffer(buf, "<f4", dw * dh, o).reshape(dh, dw).copy()
    return dict(image=image, ids=ids, image_size=(iw, ih), size=(dw, dh), dmin=dmin, dmax=dmax,
                K=K, R=R, C=C, depth=depth, type=typ)


def read_cam(path):
    toks = open(path).read().split()
    i = toks.index("extrinsic")
    E = np.array(toks[i + 1:i + 17], float).reshape(4, 4)
    j = toks.index("intrinsic")
    K = np.array(toks[j + 1:j + 10], float).reshape(3, 3)
    return E, K


def eval_args(scene):
    """tau, spacing, max_dist of the scene's manifest.json, as mvsflow eval
    arguments (repr: the shortest text that round-trips)."""
    e = json.load(open(os.path.join(scene, "manifest.json")))["eval"]
    print(" ".join(repr(float(e[k])) for k in ("tau", "spacing", "max_dist")))


def cloud(out, cloud_json, command):
    """Merge mvsflow eval's cloud.json into metrics.json (stage `convert` wrote it)."""
    res = json.load(open(os.path.join(out, "metrics.json")))
    c = json.load(open(cloud_json))
    c["scorer"] = "mvsflow eval"
    c["command"] = command
    c["file"] = os.path.basename(cloud_json)
    res["cloud"] = c
    name = res["scene"]
    if c["accuracy"] > 5 * c["tau"]:
        res["notes"].append("mean (clamped) prediction-to-GT distance is > 5 tau: the frames may not agree")
        print(f"[{name}] note: {res['notes'][-1]}")
    json.dump(res, open(os.path.join(out, "metrics.json"), "w"), indent=1)
    print(f"[{name}] cloud (mvsflow eval, voxel {c['spacing']:.4f}, clamp): {c['pred_points_input']} pts "
          f"({c['pred_points_decimated']} after decimation; {c['gt_points_scored']} GT), "
          f"P {c['precision']:.4f} R {c['recall']:.4f} F {c['fscore']:.4f}, tau {c['tau']:.4f}, "
          f"accuracy {c['accuracy']:.4f} completeness {c['completeness']:.4f}")


def main():
    if len(sys.argv) >= 2 and sys.argv[1] == "eval-args":
        return eval_args(sys.argv[2])
    if len(sys.argv) >= 2 and sys.argv[1] == "cloud":
        return cloud(sys.argv[2], sys.argv[3], sys.argv[4:])
    ap = argparse.ArgumentParser()
    ap.add_argument("stage", choices=["convert"])
    ap.add_argument("--scene", required=True)
    ap.add_argument("--work", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--times", nargs="*", default=[])
    a = ap.parse_args()
    scene, work, out = a.scene, a.work, a.out
    name = os.path.basename(os.path.normpath(scene))
    os.makedirs(os.path.join(out, "depth"), exist_ok=True)
    notes = []

    # OpenMVS image ID = index in images.txt order (InterfaceCOLMAP keeps the
    # file order); the dmap also names its image, which is what maps it to a view
    colmap_names = {}
    lines = [l for l in open(os.path.join(scene, "sparse/images.txt")) if not l.startswith("#")]
    for l in lines[0::2]:
        p = l.split()
        if len(p) >= 10:
            colmap_names[len(colmap_names)] = p[9]
    views = sorted(int(os.path.splitext(f)[0]) for f in os.listdir(os.path.join(scene, "images"))
                   if re.fullmatch(r"\d{8}\.\w+", f))

    # ---- dmap -> PFM
    dmaps = {}
    for f in sorted(os.listdir(work)):
        m = re.fullmatch(r"depth(\d+)\.dmap", f)
        if not m:
            continue
        d = read_dmap(os.path.join(work, f))
        base = os.path.basename(d["image"])
        view = int(os.path.splitext(base)[0])
        if colmap_names.get(d["ids"][0]) not in (None, base):
            notes.append(f"{f}: reference ID {d['ids'][0]} is {colmap_names.get(d['ids'][0])} in images.txt order but the dmap names {base}")
        if view in dmaps:
            notes.append(f"{f}: second depth map for view {view}; ignored")
            continue
        d["file"] = f
        dmaps[view] = d

    frame_err = dict(R=0.0, C=0.0, K=0.0)
    pooled = dict(valid=0, have=0, w1=0, w2=0, w5=0, absrel=0.0)
    per_view = []
    for v in views:
        gt = read_pfm(os.path.join(scene, "depths", f"{v:08d}.pfm"))
        H, W = gt.shape
        E, Kc = read_cam(os.path.join(scene, "cams", f"{v:08d}_cam.txt"))
        if v in dmaps:
            d = dmaps[v]
            dep = d["depth"].astype(np.float32)
            dep[~np.isfinite(dep)] = 0
            dep[dep < 0] = 0
            dh, dw = dep.shape
            s = W / dw
            # frame check: the dmap's pose against the MVSNet cam (world-to-camera)
            Rw, tw = E[:3, :3], E[:3, 3]
            frame_err["R"] = max(frame_err["R"], float(np.abs(d["R"] - Rw).max()))
            frame_err["C"] = max(frame_err["C"], float(np.abs(d["C"] - (-Rw.T @ tw)).max()))
            Ks = Kc.copy(); Ks[:2] /= s
            Ks[0, 2] = (Kc[0, 2] + 0.5) / s - 0.5; Ks[1, 2] = (Kc[1, 2] + 0.5) / s - 0.5
            frame_err["K"] = max(frame_err["K"], float(np.abs(d["K"] - Ks).max()))
            # OpenMVS pixel (c, r) <-> GT pixel nearest to (c*s, r*s)
            rr = np.clip(np.rint(np.arange(dh) * s).astype(int), 0, H - 1)
            cc = np.clip(np.rint(np.arange(dw) * s).astype(int), 0, W - 1)
            g = gt[np.ix_(rr, cc)]
        else:
            notes.append(f"view {v:08d}: no OpenMVS depth map (counted as all missing)")
            dep = np.zeros_like(gt); g = gt; dh, dw = gt.shape
        write_pfm(os.path.join(out, "depth", f"{v:08d}.pfm"), dep)
        valid = np.isfinite(g) & (g > 0)       # eval.depth: GT valid = finite > 0
        both = valid & (dep > 0)               # present = finite > 0 (non-finite / negative set to 0 above)
        rel = np.abs(dep[both] - g[both]) / g[both]
        st = dict(view=v, size=[int(dw), int(dh)], valid=int(valid.sum()), have=int(both.sum()),
                  w1=int((rel < 0.01).sum()), w2=int((rel < 0.02).sum()), w5=int((rel < 0.05).sum()),
                  absrel=float(rel.sum()))
        for k in pooled:
            pooled[k] += st[k]
        st["completeness"] = st["have"] / max(st["valid"], 1)
        st["within_1pct_all"] = st["w1"] / max(st["valid"], 1)
        per_view.append(st)
    hv = max(pooled["have"], 1)
    depth = dict(views=len(views), views_with_depth=len(dmaps),
                 depth_size=sorted({tuple(d["size"]) for d in dmaps.values()}),
                 completeness=pooled["have"] / max(pooled["valid"], 1),
                 within_1pct=pooled["w1"] / hv, within_2pct=pooled["w2"] / hv, within_5pct=pooled["w5"] / hv,
                 abs_rel=pooled["absrel"] / hv,
                 within_1pct_all=pooled["w1"] / max(pooled["valid"], 1),
                 pixels_valid_gt=pooled["valid"], pixels_both=pooled["have"],
                 frame_check_max_abs=frame_err, per_view=per_view)

    times = {}
    for t in a.times:
        step = os.path.basename(t).replace("time_", "").replace(".txt", "")
        txt = open(t).read()
        get = lambda key: re.search(re.escape(key) + r":\s*(\S+)", txt).group(1)
        wall = get("Elapsed (wall clock) time (h:mm:ss or m:ss)").split(":")
        wall_s = sum(float(x) * 60 ** i for i, x in enumerate(reversed(wall)))
        times[step] = dict(wall_s=round(wall_s, 2),
                           cpu_s=round(float(get("User time (seconds)")) + float(get("System time (seconds)")), 2),
                           peak_rss_mb=round(int(get("Maximum resident set size (kbytes)")) / 1024, 1),
                           exit=int(get("Exit status")))
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
    res = dict(scene=name, cpu=cpu, times=times, depth=depth, cloud=None, notes=notes)
    json.dump(res, open(os.path.join(out, "metrics.json"), "w"), indent=1)
    print(f"[{name}] depth: {len(dmaps)}/{len(views)} maps {depth['depth_size']}, completeness {depth['completeness']:.3f}, "
          f"within 1/2/5 % {depth['within_1pct']:.3f}/{depth['within_2pct']:.3f}/{depth['within_5pct']:.3f}, "
          f"within 1 % of all {depth['within_1pct_all']:.3f}, abs-rel {depth['abs_rel']:.4f}")
    print(f"[{name}] frame check (max abs dmap vs cams): R {frame_err['R']:.2e} C {frame_err['C']:.2e} K {frame_err['K']:.2e}")
    for n in notes:
        print(f"[{name}] note: {n}")


if __name__ == "__main__":
    main()
PYEOF

# ---------------------------------------------------------------- per scene
timed() {  # timed NAME CMD...: run CMD under nice, /usr/bin/time -v into $W/time_NAME.txt
    local name=$1; shift
    echo "[$SCENE_NAME] $name: $*"
    if ! /usr/bin/time -v -o "$W/time_$name.txt" nice -n 19 "$@" > "$W/$name.stdout" 2>&1; then
        tail -n 30 "$W/$name.stdout" >&2
        die "$name failed on $SCENE_NAME (log: $W/$name.stdout)"
    fi
}

SCENES=()
for SCENE_ARG in "$@"; do   # resolve all paths before any cd
    SCENES+=("$(cd "$SCENE_ARG" 2>/dev/null && pwd)") || die "scene folder $SCENE_ARG not found"
done
SCENES_DONE=()
for SCENE in "${SCENES[@]}"; do
    SCENE_NAME=$(basename "$SCENE")
    for f in images sparse/cameras.txt sparse/images.txt sparse/points3D.txt depths cams gt.ply manifest.json; do
        [ -e "$SCENE/$f" ] || die "$SCENE/$f is missing (not a held-out scene folder?)"
    done
    W="$WORK_ROOT/$SCENE_NAME"
    O="$OUT_ROOT/$SCENE_NAME"
    if [ "$SKIP_RUN" = 1 ]; then
        echo "[$SCENE_NAME] OPENMVS_SKIP_RUN=1: reusing the OpenMVS outputs in $W"
        [ -f "$W/scene_dense.ply" ] || die "OPENMVS_SKIP_RUN=1 but $W/scene_dense.ply is missing (run without OPENMVS_SKIP_RUN first)"
        ls "$W"/depth*.dmap > /dev/null 2>&1 || die "OPENMVS_SKIP_RUN=1 but $W has no depth*.dmap (run without OPENMVS_SKIP_RUN first)"
        rm -rf "$O"
        mkdir -p "$O"
    else
        rm -rf "$W" "$O"
        mkdir -p "$W" "$O"
        ln -s "$SCENE/images" "$W/images"
        ln -s "$SCENE/sparse" "$W/sparse"
        cd "$W"
        timed interface "$BIN/InterfaceCOLMAP" -w "$W" -i "$W/" -o "$W/scene.mvs" --max-threads "$THREADS" --process-priority -3
        # shellcheck disable=SC2086
        timed densify "$BIN/DensifyPointCloud" -w "$W" -i scene.mvs -o scene_dense.mvs --max-threads "$THREADS" --process-priority -3 ${OPENMVS_DENSIFY_ARGS:-}
        [ -f "$W/scene_dense.ply" ] || die "DensifyPointCloud wrote no $W/scene_dense.ply"
        ls "$W"/depth*.dmap > /dev/null 2>&1 || die "DensifyPointCloud kept no depth*.dmap in $W"
    fi
    cp "$W"/*.log "$O"/ 2>/dev/null || true
    TIMES=()
    for t in "$W/time_interface.txt" "$W/time_densify.txt"; do
        [ -f "$t" ] && TIMES+=("$t")
    done
    # dmap -> PFM, depth metrics -> metrics.json; the cloud as OpenMVS wrote it
    # (mvsflow's PLY reader skips its normals and view lists)
    cp "$W/scene_dense.ply" "$O/openmvs_dense.ply"
    nice -n 19 python3 "$SCORER" convert --scene "$SCENE" --work "$W" --out "$O" --times "${TIMES[@]}"
    # the cloud: mvsflow eval with eval-heldout.toml's eval.pointcloud settings
    read -r TAU SPACING MAX_DIST < <(python3 "$SCORER" eval-args "$SCENE") \
        || die "no eval.tau / spacing / max_dist in $SCENE/manifest.json"
    CLOUD_CMD=("$MVSFLOW_BIN" eval --pred "$O/openmvs_dense.ply" --gt "$SCENE/gt.ply" --tau "$TAU" --spacing "$SPACING"
               --decimation voxel --max-dist "$MAX_DIST" --clamp --json "$O/cloud.json")
    echo "[$SCENE_NAME] cloud: ${CLOUD_CMD[*]}"
    nice -n 19 "${CLOUD_CMD[@]}" > "$O/cloud.stdout" 2>&1 || { cat "$O/cloud.stdout" >&2; die "mvsflow eval failed on $SCENE_NAME"; }
    [ -f "$O/cloud.json" ] || die "mvsflow eval wrote no $O/cloud.json"
    python3 "$SCORER" cloud "$O" "$O/cloud.json" "${CLOUD_CMD[@]}"
    SCENES_DONE+=("$O/metrics.json")
done

# ---------------------------------------------------------------- summary
python3 - "$OUT_ROOT/summary.md" "${SCENES_DONE[@]}" <<'PYEOF'
import json, sys
out, files = sys.argv[1], sys.argv[2:]
rows = [json.load(open(f)) for f in files]
L = [f"OpenMVS (InterfaceCOLMAP + DensifyPointCloud, defaults) on the held-out set; CPU: {rows[0]['cpu']}",
     "Cloud: mvsflow eval (voxel decimation at eval.spacing, outliers clamped at eval.max_dist, P/R/F at eval.tau), "
     "as graphs/eval-heldout.toml scores the network. Depth: eval.depth's pixel rules.", "",
     "| scene | compl. | <1 % | <2 % | <5 % | <1 % of all | abs-rel | P | R | F | points | voxel pts | GT pts | densify wall s | CPU s | peak RSS MB |",
     "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
for r in rows:
    d, c, t = r["depth"], r["cloud"], r["times"].get("densify", {})
    L.append(f"| {r['scene']} | {d['completeness']:.3f} | {d['within_1pct']:.3f} | {d['within_2pct']:.3f} | "
             f"{d['within_5pct']:.3f} | {d['within_1pct_all']:.3f} | {d['abs_rel']:.4f} | {c['precision']:.4f} | "
             f"{c['recall']:.4f} | {c['fscore']:.4f} | {c['pred_points_input']} | {c['pred_points_decimated']} | "
             f"{c['gt_points_scored']} | {t.get('wall_s')} | {t.get('cpu_s')} | {t.get('peak_rss_mb')} |")
open(out, "w").write("\n".join(L) + "\n")
print("\n".join(L))
print(f"wrote {out}")
PYEOF
