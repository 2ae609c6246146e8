//! Every kind of bad input gives one clear error naming the file (and line
//! where there is one), exits non-zero and never panics.

use std::path::Path;

use crate::common::{
    expect_clean_failure, mvsflow_in, small_scene, write_colmap, write_graph, write_mvsnet,
};

const MVSNET_GRAPH: &str = "[nodes.scene]\ntype = \"io.mvsnet_scene\"\ndir = \"scene\"\n";
const COLMAP_GRAPH: &str = "[nodes.scene]\ntype = \"io.colmap_scene\"\ndir = \"ws\"\n";

fn run(dir: &Path, graph: &str) -> String {
    write_graph(dir, "g.toml", graph);
    let out = dir.join("out");
    expect_clean_failure(&mvsflow_in(
        dir,
        &[
            "run",
            "g.toml",
            "--out",
            out.to_str().unwrap(),
            "--no-progress",
        ],
    ))
}

/// The error lines of `err` for a snapshot: the temporary directory written
/// as `<dir>`, and the item that failed first (views run in parallel) as
/// `<item>`; log lines (timestamped) are left out.
fn normalised(err: &str, dir: &Path) -> String {
    err.lines()
        .filter(|l| l.starts_with("error:"))
        .map(|l| {
            let l = l.replace(dir.to_str().unwrap(), "<dir>");
            match l.split_once(" on item ") {
                Some((head, rest)) => match rest.split_once(':') {
                    Some((_, tail)) => format!("{head} on item <item>:{tail}"),
                    None => l.clone(),
                },
                None => l,
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn mvsnet_dir() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    write_mvsnet(&dir.path().join("scene"), &small_scene(3));
    dir
}

#[test]
fn malformed_toml() {
    let dir = tempfile::tempdir().unwrap();
    let err = run(dir.path(), "[nodes.scene\ntype = \"io.synthetic_scene\"\n");
    assert!(
        err.contains("invalid TOML") && err.contains("g.toml:1:"),
        "{err}"
    );
}

#[test]
fn unknown_node_type() {
    let dir = tempfile::tempdir().unwrap();
    let err = run(dir.path(), "[nodes.scene]\ntype = \"io.synthetic_scen\"\n");
    assert!(
        err.contains("unknown node type `io.synthetic_scen`") && err.contains("g.toml:2:8"),
        "{err}"
    );
}

#[test]
fn node_reading_its_own_missing_output() {
    let dir = tempfile::tempdir().unwrap();
    let err = run(
        dir.path(),
        "[nodes.a]\ntype = \"io.ply_writer\"\ninputs = { points = \"b.points\" }\n[nodes.b]\ntype = \"fusion.backproject\"\ninputs = { depth = \"s.depth\", views = \"s.views\" }\n[nodes.s]\ntype = \"io.synthetic_scene\"\n[nodes.c]\ntype = \"io.pfm_writer\"\ninputs = { depth = \"c.depth\" }\n",
    );
    // `c` feeds itself: pfm_writer has no outputs, so this is an unknown port;
    // a real cycle needs a node with both, tested in core. Here: clear error.
    assert!(err.contains("has no output port `depth`"), "{err}");
}

#[test]
fn missing_images() {
    let dir = mvsnet_dir();
    std::fs::remove_dir_all(dir.path().join("scene/images")).unwrap();
    let err = run(dir.path(), MVSNET_GRAPH);
    assert!(err.contains("images"), "{err}");
}

#[test]
fn missing_one_image() {
    let dir = mvsnet_dir();
    std::fs::remove_file(dir.path().join("scene/images/00000002.png")).unwrap();
    let err = run(dir.path(), MVSNET_GRAPH);
    assert!(err.contains("00000002"), "{err}");
}

#[test]
fn cam_txt_with_11_numbers() {
    let dir = mvsnet_dir();
    let cam = dir.path().join("scene/cams/00000001_cam.txt");
    std::fs::write(&cam, "extrinsic\n1 0 0 0\n0 1 0 0\n\nintrinsic\n100 0 32\n").unwrap();
    let err = run(dir.path(), MVSNET_GRAPH);
    assert!(
        err.contains("00000001_cam.txt") && err.contains("11"),
        "{err}"
    );
    insta::assert_snapshot!(normalised(&err, dir.path()));
}

#[test]
fn non_invertible_pose() {
    let dir = mvsnet_dir();
    let cam = dir.path().join("scene/cams/00000000_cam.txt");
    let text = std::fs::read_to_string(&cam).unwrap();
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    lines[1] = "0 0 0 0".into(); // first rotation row zero: singular
    std::fs::write(&cam, lines.join("\n")).unwrap();
    let err = run(dir.path(), MVSNET_GRAPH);
    assert!(err.contains("00000000_cam.txt"), "{err}");
    assert!(
        err.to_lowercase().contains("invert") || err.contains("singular"),
        "{err}"
    );
}

#[test]
fn corrupt_image() {
    let dir = mvsnet_dir();
    std::fs::write(
        dir.path().join("scene/images/00000001.png"),
        b"\x89PNG\r\n\x1a\nnot really",
    )
    .unwrap();
    let err = run(dir.path(), MVSNET_GRAPH);
    assert!(err.contains("00000001.png"), "{err}");
    insta::assert_snapshot!(normalised(&err, dir.path()));
}

#[test]
fn pair_txt_naming_missing_view() {
    let dir = mvsnet_dir();
    let pair = dir.path().join("scene/pair.txt");
    let text = std::fs::read_to_string(&pair)
        .unwrap()
        .replacen("2 ", "7 ", 1);
    std::fs::write(&pair, text).unwrap();
    let err = run(dir.path(), MVSNET_GRAPH);
    assert!(err.contains("pair.txt") && err.contains('7'), "{err}");
    insta::assert_snapshot!(normalised(&err, dir.path()));
}

#[test]
fn truncated_cameras_bin() {
    let dir = tempfile::tempdir().unwrap();
    let ws = dir.path().join("ws");
    write_colmap(&ws, &small_scene(3));
    // cameras.bin preferred over text: 1 camera announced, 10 bytes given.
    std::fs::write(
        ws.join("sparse/cameras.bin"),
        [1u8, 0, 0, 0, 0, 0, 0, 0, 2, 0],
    )
    .unwrap();
    std::fs::write(ws.join("sparse/images.bin"), 0u64.to_le_bytes()).unwrap();
    std::fs::write(ws.join("sparse/points3D.bin"), 0u64.to_le_bytes()).unwrap();
    let err = run(dir.path(), COLMAP_GRAPH);
    assert!(
        err.contains("cameras.bin") && err.contains("truncated"),
        "{err}"
    );
    insta::assert_snapshot!(normalised(&err, dir.path()));
}

#[test]
fn distorted_colmap_camera() {
    let dir = tempfile::tempdir().unwrap();
    let ws = dir.path().join("ws");
    write_colmap(&ws, &small_scene(3));
    let cams = ws.join("sparse/cameras.txt");
    let text = std::fs::read_to_string(&cams).unwrap();
    // Camera 2 becomes OPENCV: fx fy cx cy k1 k2 p1 p2.
    let text: Vec<String> = text
        .lines()
        .map(|l| {
            if l.starts_with("2 PINHOLE") {
                format!("{} 0.1 0 0 0", l.replace("PINHOLE", "OPENCV"))
            } else {
                l.to_string()
            }
        })
        .collect();
    std::fs::write(&cams, text.join("\n")).unwrap();
    let err = run(dir.path(), COLMAP_GRAPH);
    assert!(err.contains("undistort"), "{err}");
}

#[test]
fn image_size_differs_from_camera() {
    let dir = tempfile::tempdir().unwrap();
    let ws = dir.path().join("ws");
    write_colmap(&ws, &small_scene(3));
    image::RgbImage::new(40, 30)
        .save(ws.join("images/view_1.png"))
        .unwrap();
    let err = run(dir.path(), COLMAP_GRAPH);
    assert!(err.contains("view_1.png") && err.contains("40"), "{err}");
    insta::assert_snapshot!(normalised(&err, dir.path()));
}

#[test]
fn output_dir_not_writable() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("file"), "x").unwrap();
    write_graph(
        dir.path(),
        "g.toml",
        "[nodes.scene]\ntype = \"io.synthetic_scene\"\n",
    );
    let o = mvsflow_in(dir.path(), &["run", "g.toml", "--out", "file/out"]);
    let err = expect_clean_failure(&o);
    assert!(
        err.contains("cannot write to the output directory `file/out`"),
        "{err}"
    );
}

/// No point passes the check (every view has one source, the check needs
/// two): a warning with the kept fractions, an empty cloud, exit 0.
#[test]
fn stitch_with_no_consistent_point_writes_an_empty_cloud() {
    let dir = tempfile::tempdir().unwrap();
    write_graph(
        dir.path(),
        "g.toml",
        "[nodes.scene]\ntype = \"io.synthetic_scene\"\nwidth = 32\nheight = 24\nviews = 3\nneighbours = 1\n\
         [nodes.stitch]\ntype = \"fusion.dcc_stitch\"\ninputs = { depth = \"scene.depth\", views = \"scene.views\" }\n\
         [nodes.ply]\ntype = \"io.ply_writer\"\ninputs = { points = \"stitch.points\" }\n",
    );
    let o = mvsflow_in(
        dir.path(),
        &["run", "g.toml", "--out", "out", "--no-progress"],
    );
    let err = crate::common::stderr(&o);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("stitch: no point passed the consistency check")
            && err.contains("kept fractions: 00000000 0.0000"),
        "{err}"
    );
    assert!(err.contains("view `00000001` has one source view"), "{err}");
    let cloud = mvsflow_nodes::formats::ply::read_ply(dir.path().join("out/points.ply")).unwrap();
    assert!(cloud.is_empty());
}

/// Node types' own rules are validation errors at the parameter's value,
/// reported by `mvsflow validate` before anything runs.
#[test]
fn node_rules_are_validation_errors_with_spans() {
    let dir = tempfile::tempdir().unwrap();
    write_graph(
        dir.path(),
        "g.toml",
        r#"[nodes.scene]
type = "io.synthetic_scene"

[nodes.fnet]
type = "net.feature_encoder"
inputs = { views = "scene.views" }

[nodes.cnet]
type = "net.context_encoder"
inputs = { views = "scene.views" }

[nodes.plan]
type = "net.cascade"
inputs = { features = "fnet.features" }

[nodes.volume]
type = "net.epipolar_volume"
inputs = { features = "fnet.features", hypotheses = "plan.hypotheses" }
aggregation = ["mean", "max"]

[nodes.gru]
type = "net.gru_iterator"
inputs = { volume = "volume.volume", context = "cnet.context" }
aggregation = ["mean"]

[nodes.points]
type = "fusion.backproject"
inputs = { depth = "gru.depth", views = "scene.views" }

[nodes.stitch]
type = "fusion.dcc_stitch"
inputs = { depth = "gru.depth", views = "scene.views" }
bbox = [0, 0, 0, 1, 1]

[nodes.eval]
type = "eval.pointcloud"
inputs = { points = "stitch.points", gt = "points.points" }
mask_box = [0, 0, 2, 1, 1, 1]
"#,
    );
    let err = expect_clean_failure(&mvsflow_in(dir.path(), &["validate", "g.toml"]));
    insta::assert_snapshot!(err);
}

/// A graph from someone else cannot write outside the run's output
/// directory: absolute output paths and `..` that leave it are validation
/// errors naming the node and parameter, and nothing is written.
#[test]
fn output_paths_that_leave_the_output_directory_are_refused() {
    for file in ["../../escaped.ply", "/tmp/mvsflow-absolute-escape.ply"] {
        let dir = tempfile::tempdir().unwrap();
        let graph = format!(
            "[nodes.scene]\ntype = \"io.synthetic_scene\"\nwidth = 32\nheight = 24\nviews = 2\n\
             [nodes.cloud]\ntype = \"fusion.backproject\"\ninputs = {{ depth = \"scene.depth\", views = \"scene.views\" }}\n\
             [nodes.ply]\ntype = \"io.ply_writer\"\ninputs = {{ points = \"cloud.points\" }}\nfile = \"{file}\"\n"
        );
        let err = run(dir.path(), &graph);
        assert!(
            err.contains("node `ply`")
                && err.contains("parameter `file`")
                && err.contains("leaves the run's output directory"),
            "{err}"
        );
        assert!(!dir.path().join("../escaped.ply").exists());
        assert!(!Path::new("/tmp/mvsflow-absolute-escape.ply").exists());
    }
}
