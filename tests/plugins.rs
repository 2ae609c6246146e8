//! Plugins end to end: the example plugin built from the workspace, loaded
//! by `--plugin` and by `[plugins]`, running between the network and the
//! writers; and deliberately broken plugins, each of which must give a
//! clear error naming the plugin file and node, never a crash.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use mvsflow_nodes::formats::pfm;
use mvsflow_nodes::scene::DepthMap;
use mvsflow_nodes::synthetic::{SceneParams, SyntheticScene};

use crate::common::{
    expect_clean_failure, mvsflow, mvsflow_bin, mvsflow_in, project_root, stderr, stdout,
    write_graph,
};

/// The target directory and profile folder this test binary was built in
/// (`<target>/<profile>/deps/integration-<hash>`).
fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("the test binary has a path");
    exe.parent()
        .and_then(Path::parent)
        .expect("the test binary lies in <target>/<profile>/deps")
        .to_path_buf()
}

fn lib_file(stem: &str) -> String {
    format!(
        "{}{stem}{}",
        std::env::consts::DLL_PREFIX,
        std::env::consts::DLL_SUFFIX
    )
}

/// Build the plugin crates into this test binary's target directory, once
/// per test run: `cargo test --workspace` compiles their unit tests but
/// does not link the `cdylib`s themselves.
fn plugins_built() -> &'static PathBuf {
    static BUILT: OnceLock<PathBuf> = OnceLock::new();
    BUILT.get_or_init(|| {
        let dir = profile_dir();
        let target = dir.parent().expect("<target>/<profile>");
        let profile = dir.file_name().and_then(|p| p.to_str()).unwrap_or("debug");
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let o = Command::new(cargo)
            .current_dir(project_root())
            .args(["build", "--offline", "--quiet"])
            .args([
                "-p",
                "mvsflow-example-depth-filter",
                "-p",
                "mvsflow-broken-plugin",
            ])
            .args([
                "--profile",
                if profile == "debug" { "dev" } else { profile },
            ])
            .arg("--target-dir")
            .arg(target)
            .output()
            .expect("cargo runs");
        assert!(
            o.status.success(),
            "building the plugins failed:\n{}",
            String::from_utf8_lossy(&o.stderr)
        );
        dir
    })
}

/// The example plugin (`depthfilter`), built from plugins/example-depth-filter.
pub fn example_plugin() -> PathBuf {
    let p = plugins_built().join(lib_file("mvsflow_depth_filter"));
    assert!(p.is_file(), "{} was built", p.display());
    p
}

/// The broken fixtures (plugins/tests-broken).
fn broken_plugin() -> PathBuf {
    let p = plugins_built().join(lib_file("mvsflow_broken_plugin"));
    assert!(p.is_file(), "{} was built", p.display());
    p
}

fn s(p: &Path) -> &str {
    p.to_str().expect("UTF-8 path")
}

/// Mean |d - gt| / gt over pixels where both have depth; `None` if none do.
fn abs_rel(depth: &DepthMap, gt: &DepthMap) -> Option<f64> {
    assert_eq!((depth.width, depth.height), (gt.width, gt.height));
    let (mut sum, mut n) = (0.0, 0usize);
    for (d, g) in depth.data.iter().zip(&gt.data) {
        if *g > 0.0 && *d > 0.0 && d.is_finite() {
            sum += ((d - g).abs() / g) as f64;
            n += 1;
        }
    }
    (n > 0).then(|| sum / n as f64)
}

/// `gt` averaged over `factor`×`factor` blocks (the network's 1/4 resolution).
fn downsample(gt: &DepthMap, factor: u32) -> DepthMap {
    let mut out = DepthMap::new(gt.width / factor, gt.height / factor);
    for r in 0..out.height {
        for c in 0..out.width {
            let block: Vec<f32> = (0..factor * factor)
                .map(|i| gt.get(c * factor + i % factor, r * factor + i / factor))
                .filter(|d| *d > 0.0)
                .collect();
            if !block.is_empty() {
                out.set(c, r, block.iter().sum::<f32>() / block.len() as f32);
            }
        }
    }
    out
}

fn gt_depths(views: usize, width: u32, height: u32, seed: u64) -> Vec<DepthMap> {
    let scene = SyntheticScene::new(SceneParams {
        width,
        height,
        views,
        neighbours: views - 1,
        seed,
        ..Default::default()
    });
    (0..views)
        .map(|i| (*scene.render(i).unwrap().gt_depth.unwrap()).clone())
        .collect()
}

#[test]
fn nodes_lists_plugin_nodes_with_their_origin_only_when_loaded() {
    let lib = example_plugin();
    let o = mvsflow(&["nodes", "--plugin", s(&lib)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(text.contains("depthfilter.median  [per-item]"), "{text}");
    let canonical = lib.canonicalize().unwrap();
    assert!(
        text.contains(&format!("from plugin {}", canonical.display())),
        "{text}"
    );
    assert!(
        text.contains("io.pfm_writer"),
        "built-in nodes still listed"
    );

    let o = mvsflow(&["nodes", "--json", "--plugin", s(&lib)]);
    let json: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let median = json
        .as_array()
        .unwrap()
        .iter()
        .find(|n| n["name"] == "depthfilter.median")
        .expect("plugin node in --json");
    assert_eq!(median["origin"], s(&canonical));
    assert_eq!(median["inputs"][0]["ty"], "DepthMap");
    assert_eq!(median["params"][0]["name"], "radius");

    let o = mvsflow(&["nodes", "depthfilter.median", "--plugin", s(&lib)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = mvsflow(&["nodes", "--markdown", "--plugin", s(&lib)]);
    assert!(stdout(&o).contains(&format!(
        "### `depthfilter.median` (per-item, plugin `{}`)",
        canonical.display()
    )));

    // Without a plugin, nothing of it shows (the README reference is this).
    for args in [
        &["nodes"][..],
        &["nodes", "--markdown"],
        &["nodes", "--json"],
    ] {
        let o = mvsflow(args);
        assert!(!stdout(&o).contains("depthfilter"), "{args:?}");
    }
}

#[test]
fn ablation_graph_filters_the_network_depth() {
    let lib = example_plugin();
    let out = tempfile::tempdir().unwrap();
    let (views, width, height, seed) = (3, 64, 48, 7);
    let o = mvsflow(&[
        "run",
        "graphs/ablations/depth-median.toml",
        "--out",
        s(out.path()),
        "--set",
        &format!("plugin={}", s(&lib)),
        "--set",
        &format!("views={views}"),
        "--set",
        &format!("width={width}"),
        "--set",
        &format!("height={height}"),
        "--set",
        &format!("seed={seed}"),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    // A graph's plugin is announced before it loads (it is code with the
    // user's rights).
    assert!(
        stderr(&o).contains(&format!("loading plugin `{}`", lib.display())),
        "{}",
        stderr(&o)
    );
    assert!(
        stdout(&o).contains("3 views; wrote 9 files"),
        "{}",
        stdout(&o)
    );
    // Until the bundled model exists the network has random (unseeded)
    // weights, so the filter's effect on the error is only reported. What
    // holds whatever the weights: the filter ran between the network and
    // the writer on every view, keeping pixels without depth empty and
    // giving every other pixel a depth from its 3×3 window (a median).
    for (i, gt) in gt_depths(views, width, height, seed).iter().enumerate() {
        let read = |dir: &str| pfm::read_pfm(out.path().join(format!("{dir}/{i:08}.pfm"))).unwrap();
        let (raw, filtered) = (read("depth_unfiltered"), read("depth"));
        assert_eq!((filtered.width, filtered.height), (width / 4, height / 4));
        let mut changed = 0;
        for r in 0..raw.height {
            for c in 0..raw.width {
                let (d, f) = (raw.get(c, r), filtered.get(c, r));
                assert_eq!(
                    d > 0.0,
                    f > 0.0,
                    "view {i} ({c}, {r}): depth kept or left empty"
                );
                let window = (r.saturating_sub(1)..(r + 2).min(raw.height)).flat_map(|y| {
                    (c.saturating_sub(1)..(c + 2).min(raw.width)).map(move |x| (x, y))
                });
                assert!(
                    f == 0.0 || window.into_iter().any(|(x, y)| raw.get(x, y) == f),
                    "view {i} ({c}, {r}): {f} is a depth of its window"
                );
                changed += usize::from(d != f);
            }
        }
        let gt = downsample(gt, 4);
        eprintln!(
            "view {i}: {changed} pixels changed; abs-rel error vs exact depth: network {:?}, after depthfilter.median {:?}",
            abs_rel(&raw, &gt),
            abs_rel(&filtered, &gt)
        );
    }
}

#[test]
fn median_plugin_undoes_speckle_on_exact_depth() {
    // [plugins] with a path relative to the graph file: a copy of the
    // plugin in a folder beside the graph.
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir(dir.path().join("plugins")).unwrap();
    std::fs::copy(
        example_plugin(),
        dir.path().join("plugins/libdepthfilter.so"),
    )
    .unwrap();
    let graph = write_graph(
        dir.path(),
        "speckle.toml",
        r#"
[graph]
name = "speckle"

[plugins]
paths = ["plugins/libdepthfilter.so"]

[nodes.scene]
type = "io.synthetic_scene"
views = 2
width = 96
height = 72
seed = 11

[nodes.speckle]
type = "depthfilter.speckle"
inputs = { depth = "scene.depth" }
fraction = 0.08
seed = 3

[nodes.median]
type = "depthfilter.median"
inputs = { depth = "speckle.depth" }

[nodes.noisy]
type = "io.pfm_writer"
inputs = { depth = "speckle.depth" }
dir = "noisy"

[nodes.filtered]
type = "io.pfm_writer"
inputs = { depth = "median.depth" }
dir = "filtered"
"#,
    );
    let out = dir.path().join("out");
    let o = mvsflow(&["run", s(&graph), "--out", s(&out)]);
    assert!(o.status.success(), "{}", stderr(&o));
    for (i, gt) in gt_depths(2, 96, 72, 11).iter().enumerate() {
        let read = |d: &str| pfm::read_pfm(out.join(format!("{d}/{i:08}.pfm"))).unwrap();
        let err = |d: &str| abs_rel(&read(d), gt).expect("exact depth everywhere");
        let (noisy, filtered) = (err("noisy"), err("filtered"));
        eprintln!("view {i}: abs-rel with speckle {noisy:.4}, after the median {filtered:.4}");
        assert!(noisy > 0.01, "speckle corrupts the depth: {noisy}");
        assert!(
            filtered < 0.25 * noisy,
            "the median removes most outliers: {filtered} vs {noisy}"
        );
    }
}

/// A graph running plugin node `node_type` on the exact depth of a tiny scene.
fn one_node_graph(dir: &Path, plugin: &Path, node_type: &str) -> PathBuf {
    write_graph(
        dir,
        "main.toml",
        &format!(
            r#"[graph]
name = "one"

[plugins]
paths = ["{}"]

[nodes.scene]
type = "io.synthetic_scene"
views = 2
width = 32
height = 24

[nodes.node]
type = "{node_type}"
inputs = {{ depth = "scene.depth" }}

[nodes.write]
type = "io.pfm_writer"
inputs = {{ depth = "node.depth" }}
"#,
            s(plugin)
        ),
    )
}

/// Run a one-node graph of a broken plugin; its error, cleaned of paths.
fn broken_run(node_type: &str) -> String {
    let dir = tempfile::tempdir().unwrap();
    let lib = broken_plugin();
    let graph = one_node_graph(dir.path(), &lib, node_type);
    // One view in flight, so the first view is the one that fails.
    let out = dir.path().join("out");
    let o = mvsflow(&["run", s(&graph), "--out", s(&out), "--max-in-flight", "1"]);
    assert_eq!(o.status.code(), Some(1), "a clean failure, not a crash");
    let err = stderr(&o);
    assert!(
        err.contains(&format!("plugin node `{node_type}`")),
        "names the node: {err}"
    );
    let canonical = lib.canonicalize().unwrap();
    assert!(err.contains(s(&canonical)), "names the plugin file: {err}");
    // The error line (the log may hold the same text with a timestamp).
    err.lines()
        .filter(|l| l.starts_with("error:"))
        .collect::<Vec<_>>()
        .join("\n")
        .replace(s(&canonical), "<plugin>")
}

#[test]
fn a_panicking_node_is_an_error_on_that_node() {
    let err = broken_run("broken.panics");
    assert!(
        err.contains("panicked: broken.panics always panics (24×32 input) (at plugins/tests-broken/src/lib.rs:"),
        "{err}"
    );
    assert!(
        !err.contains("thread '"),
        "the panic is reported once, as the node's error: {err}"
    );
}

#[test]
fn a_view_claiming_more_than_its_buffer_is_refused_unread() {
    let err = broken_run("broken.short");
    assert!(
        err.contains("plugin node `broken.short`")
            && err.contains("output `depth` returned a tensor of shape 24×32 that describes elements at offsets 0..=767 but holds 736 (its len)"),
        "{err}"
    );
}

#[test]
fn a_tensor_of_the_wrong_shape_is_refused() {
    let err = broken_run("broken.wrong_shape");
    insta::assert_snapshot!(err.trim(), @"error: node `node` failed on item 00000000: plugin node `broken.wrong_shape` (<plugin>): output `depth` returned a tensor of shape 24×33, but the port declares the shape of input `depth`, 24×32");
    let err = broken_run("broken.wrong_rank");
    insta::assert_snapshot!(err.trim(), @"error: node `node` failed on item 00000000: plugin node `broken.wrong_rank` (<plugin>): output `depth` returned a tensor of shape 768, but DepthMap is H×W (2 dimensions)");
    let err = broken_run("broken.wrong_dtype");
    insta::assert_snapshot!(err.trim(), @"error: node `node` failed on item 00000000: plugin node `broken.wrong_dtype` (<plugin>): output `depth` returned a tensor of i32, but DepthMap takes f32");
}

#[test]
fn a_node_error_carries_the_plugin_message() {
    let err = broken_run("broken.fails");
    assert!(err.contains("refusing to run: no reason"), "{err}");
}

/// `mvsflow nodes --plugin LIB` with `MVSFLOW_BROKEN=variant`: the error line.
fn load_error(lib: &Path, variant: &str) -> String {
    let o = Command::new(mvsflow_bin())
        .args(["nodes", "--plugin", s(lib)])
        .env("MVSFLOW_BROKEN", variant)
        .output()
        .unwrap();
    let err = expect_clean_failure(&o);
    assert_eq!(o.status.code(), Some(1));
    assert!(err.contains(s(lib)), "names the plugin file: {err}");
    err.replace(s(lib), "<plugin>").trim().to_string()
}

#[test]
fn a_plugin_for_another_abi_version_is_refused_with_both_versions() {
    let err = load_error(&broken_plugin(), "abi");
    insta::assert_snapshot!(err, @"error: plugin `<plugin>` was built for plugin ABI version 999, but this mvsflow speaks version 2: rebuild the plugin against a mvsflow-plugin-api with ABI_VERSION = 2");
}

#[test]
fn a_plugin_without_a_table_or_with_an_unmapped_port_type_is_refused() {
    let err = load_error(&broken_plugin(), "null");
    assert!(err.contains("returned no plugin table"), "{err}");
    let err = load_error(&broken_plugin(), "port");
    insta::assert_snapshot!(err, @"error: plugin `<plugin>`, node `broken.mesher`: output `mesh` has port type `TriangleMesh`, which does not cross the plugin boundary (types that do: DepthMap)");
}

#[test]
fn libraries_that_are_not_plugins_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let fake = dir.path().join("libfake.so");
    std::fs::write(&fake, "not a shared library\n").unwrap();
    let err = load_error(&fake, "");
    assert!(
        err.starts_with("error: cannot load plugin `<plugin>`: "),
        "{err}"
    );

    let missing = dir.path().join("libmissing.so");
    let o = mvsflow(&["nodes", "--plugin", s(&missing)]);
    let err = expect_clean_failure(&o);
    assert!(
        err.contains(&format!("plugin `{}` does not exist", missing.display())),
        "{err}"
    );

    // A real shared library without the entry symbol.
    let libm = [
        "/lib/x86_64-linux-gnu/libm.so.6",
        "/usr/lib/x86_64-linux-gnu/libm.so.6",
        "/lib64/libm.so.6",
        "/usr/lib/libm.so.6",
        "/usr/lib/libSystem.B.dylib",
    ]
    .iter()
    .map(Path::new)
    .find(|p| p.is_file());
    match libm {
        Some(libm) => {
            let err = load_error(libm, "");
            insta::assert_snapshot!(err, @"error: `<plugin>` is not an mvsflow plugin: it exports no `mvsflow_plugin_entry` symbol (a plugin calls `mvsflow_plugin_api::export_plugin!`)");
        }
        None => eprintln!("no system libm found: skipping the missing-entry-symbol case"),
    }
}

#[test]
fn bad_plugin_paths_in_a_graph_are_located() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("notes.so"), "text").unwrap();
    write_graph(
        dir.path(),
        "main.toml",
        r#"[graph]
name = "bad"

[plugins]
paths = ["missing/libnothing.so", "notes.so", 3]

[nodes.scene]
type = "io.synthetic_scene"
"#,
    );
    let o = mvsflow_in(dir.path(), &["validate", "main.toml"]);
    let err = expect_clean_failure(&o);
    // The announcement of a plugin about to load (tested with the ablation
    // graph) carries a timestamp.
    let err: String = err
        .lines()
        .filter(|l| !l.contains("loading plugin"))
        .map(|l| format!("{l}\n"))
        .collect();
    let root = dir.path().canonicalize().unwrap();
    let err = err
        .replace(s(&root), "<dir>")
        .replace(s(dir.path()), "<dir>");
    insta::assert_snapshot!(err);
}

#[test]
fn one_library_twice_is_loaded_once_but_a_second_copy_clashes() {
    let lib = example_plugin();
    let dir = tempfile::tempdir().unwrap();
    // --plugin and [plugins] naming the same file: one registration.
    let graph = one_node_graph(dir.path(), &lib, "depthfilter.median");
    let o = mvsflow(&["validate", s(&graph), "--plugin", s(&lib)]);
    assert!(o.status.success(), "{}", stderr(&o));

    // Another file with the same namespace: every name clashes.
    let copy = dir.path().join("libcopy.so");
    std::fs::copy(&lib, &copy).unwrap();
    let graph = one_node_graph(dir.path(), &copy, "depthfilter.median");
    let o = mvsflow(&["validate", s(&graph), "--plugin", s(&lib)]);
    let err = expect_clean_failure(&o);
    let copy_c = copy.canonicalize().unwrap();
    assert!(
        err.contains(&format!(
            "plugin `{}`: node type `depthfilter.median` is already registered by plugin `{}`",
            copy_c.display(),
            lib.canonicalize().unwrap().display()
        )) || err.contains(&format!(
            "plugin `{}`: node type `depthfilter.median` is already registered by plugin `{}`",
            copy.display(),
            lib.canonicalize().unwrap().display()
        )),
        "{err}"
    );
    assert!(
        err.contains("main.toml:5:"),
        "located at the path in the graph: {err}"
    );
}

#[test]
fn run_takes_plugins_from_the_command_line_too() {
    let dir = tempfile::tempdir().unwrap();
    let graph = write_graph(
        dir.path(),
        "main.toml",
        r#"[graph]
name = "flag"

[nodes.scene]
type = "io.synthetic_scene"
views = 2
width = 32
height = 24

[nodes.median]
type = "depthfilter.median"
inputs = { depth = "scene.depth" }
radius = 2

[nodes.write]
type = "io.pfm_writer"
inputs = { depth = "median.depth" }
"#,
    );
    let out = dir.path().join("out");
    let o = mvsflow(&["validate", s(&graph)]);
    let err = expect_clean_failure(&o);
    assert!(
        err.contains("unknown node type `depthfilter.median`"),
        "{err}"
    );
    let lib = example_plugin();
    let o = mvsflow(&["run", s(&graph), "--out", s(&out), "--plugin", s(&lib)]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("2 views; wrote 2 files"),
        "{}",
        stdout(&o)
    );
    let d = pfm::read_pfm(out.join("depth/00000001.pfm")).unwrap();
    assert_eq!((d.width, d.height), (32, 24));
}
