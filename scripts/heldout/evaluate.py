#!/usr/bin/env python3
"""Score a CER-MVS checkpoint on every scene of the held-out set.

Runs graphs/eval-heldout.toml (the default pipeline: network at rescale 1
and 2, multi-resolution fusion, stitch) on each scene folder of the set
with the scene's own tolerance from its manifest.json (tau = 1 % of the
median depth), then gathers the depth metrics (share of pixels within 1 %
of the true depth, before any consistency filtering) and the cloud metrics
(precision, recall, F at tau) into one Markdown table and summary.json.

    python3 scripts/heldout/evaluate.py --weights models/world.safetensors \
        [--data data/heldout] [--out out/heldout/world] [--scenes table,facade] \
        [--mvsflow target/release/mvsflow] [--set iterations=8 ...]

Standard library only. The set is made by scripts/heldout/render_all.sh
(docs/heldout.md); never train on it.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def find_mvsflow(given):
    if given:
        return given
    for candidate in [shutil.which("mvsflow"), ROOT / "target/release/mvsflow"]:
        if candidate and Path(candidate).is_file():
            return str(candidate)
    sys.exit(
        "error: no mvsflow binary: pass --mvsflow PATH, put mvsflow on PATH "
        "(cargo install --path .), or build target/release/mvsflow (cargo build --release)"
    )


def scene_dirs(data, names):
    if not data.is_dir():
        sys.exit(f"error: {data} is not a folder; render the set first: scripts/heldout/render_all.sh {data}")
    found = sorted(p for p in data.iterdir() if (p / "manifest.json").is_file())
    if names:
        wanted = names.split(",")
        missing = [n for n in wanted if not (data / n / "manifest.json").is_file()]
        if missing:
            have = ", ".join(p.name for p in found) or "none"
            sys.exit(f"error: no scene {', '.join(missing)} in {data} (scenes there: {have})")
        found = [data / n for n in wanted]
    if not found:
        sys.exit(f"error: {data} holds no scene folder with a manifest.json")
    return found


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", required=True, help="the checkpoint to score (.safetensors / .pth)")
    ap.add_argument("--data", default=str(ROOT / "data/heldout"), help="the held-out set's folder")
    ap.add_argument("--out", default=None, help="output folder (default out/heldout/<checkpoint stem>)")
    ap.add_argument("--scenes", default="", help="comma-separated scene names (default: all)")
    ap.add_argument("--mvsflow", default=None, help="the mvsflow binary")
    ap.add_argument("--set", action="append", default=[], help="extra graph parameter NAME=VALUE")
    args = ap.parse_args()

    exe = find_mvsflow(args.mvsflow)
    weights = Path(args.weights).resolve()
    if not weights.is_file():
        sys.exit(f"error: checkpoint {weights} not found")
    out = Path(args.out or ROOT / "out/heldout" / weights.stem).resolve()
    rows = []
    for scene in scene_dirs(Path(args.data).resolve(), args.scenes):
        manifest = json.loads((scene / "manifest.json").read_text())
        ev = manifest["eval"]
        dest = out / scene.name
        cmd = [
            exe, "run", str(ROOT / "graphs/eval-heldout.toml"), "--no-progress",
            "--out", str(dest),
            "--set", f"scene={scene}",
            "--set", f"gt={scene / 'gt.ply'}",
            "--set", f"weights={weights}",
            "--set", f"tau={ev['tau']}",
            "--set", f"spacing={ev['spacing']}",
            "--set", f"max_dist={ev['max_dist']}",
        ]
        for s in args.set:
            cmd += ["--set", s]
        print(f"[{scene.name}] {manifest.get('views', '?')} views ...", flush=True)
        began = time.time()
        run = subprocess.run(cmd, capture_output=True, text=True)
        seconds = time.time() - began
        if run.returncode != 0:
            sys.stderr.write(run.stderr)
            sys.exit(f"error: mvsflow failed on {scene.name} (exit {run.returncode})")
        depth = json.loads((dest / "eval/depth.json").read_text())["summary"]
        cloud = json.loads((dest / "eval/pointcloud.json").read_text())
        within = dict(zip(depth["thresholds"], depth["within"]))
        row = {
            "scene": scene.name,
            "views": manifest.get("views"),
            "within_1pct": within.get(0.01),
            "abs_rel": depth["abs_rel"],
            "completeness": depth["completeness"],
            "precision": cloud["precision"],
            "recall": cloud["recall"],
            "fscore": cloud["fscore"],
            "tau": ev["tau"],
            "seconds": round(seconds, 1),
        }
        rows.append(row)
        print(
            f"[{scene.name}] within 1 %: {row['within_1pct']:.3f}  abs-rel {row['abs_rel']:.4f}  "
            f"P {row['precision']:.3f} R {row['recall']:.3f} F {row['fscore']:.3f}  ({seconds:.0f} s)",
            flush=True,
        )
    mean = lambda k: sum(r[k] for r in rows) / len(rows)
    table = [
        f"Checkpoint `{weights.name}` on the held-out set ({len(rows)} scenes, graphs/eval-heldout.toml)",
        "",
        "| scene | views | depth within 1 % | abs-rel | P | R | F (tau = 1 % median depth) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        table.append(
            f"| {r['scene']} | {r['views']} | {r['within_1pct']:.3f} | {r['abs_rel']:.4f} | "
            f"{r['precision']:.3f} | {r['recall']:.3f} | {r['fscore']:.3f} |"
        )
    table.append(
        f"| **mean** | | {mean('within_1pct'):.3f} | {mean('abs_rel'):.4f} | "
        f"{mean('precision'):.3f} | {mean('recall'):.3f} | {mean('fscore'):.3f} |"
    )
    text = "\n".join(table) + "\n"
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.md").write_text(text)
    (out / "summary.json").write_text(
        json.dumps({"weights": str(weights), "cpu": cpu_model(), "scenes": rows}, indent=2) + "\n"
    )
    print()
    print(text)
    print(f"wrote {out / 'summary.md'} and summary.json")


def cpu_model():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return os.uname().machine


if __name__ == "__main__":
    main()
