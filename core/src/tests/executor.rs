//! Scheduling tests: ordering, concurrency of independent items,
//! back-pressure, memory budget, failure propagation, resume.

use super::kit::{recorded, registry, write_files};
use crate::executor::{self, ExecError, ExecOptions};
use crate::graph;

fn run_graph(
    main: &str,
    opts: impl FnOnce(&mut ExecOptions),
) -> (
    tempfile::TempDir,
    Result<executor::RunReport, Box<executor::RunFailure>>,
) {
    let dir = write_files(&[("main.toml", main)]);
    let loaded = graph::load(&dir.path().join("main.toml"), &[], &registry());
    let g = loaded
        .graph
        .unwrap_or_else(|| panic!("{}", loaded.diagnostics.render(&loaded.sources, false)));
    let mut o = ExecOptions::new(dir.path().join("out"));
    o.progress = false;
    o.threads = 2;
    opts(&mut o);
    let r = executor::run(&g, &o);
    (dir, r)
}

fn chain(tag: &str, items: usize, extra: &str) -> String {
    format!(
        r#"
[nodes.src]
type = "test.source"
items = {items}
tag = "{tag}"
[nodes.a]
type = "test.map"
inputs = {{ x = "src.n" }}
tag = "{tag}"
{extra}
[nodes.b]
type = "test.map"
inputs = {{ x = "a.y" }}
add = 10.0
tag = "{tag}"
[nodes.sum]
type = "test.gather"
inputs = {{ x = "b.y" }}
tag = "{tag}"
[nodes.w]
type = "test.write"
inputs = {{ x = "b.y" }}
[nodes.total]
type = "test.write"
inputs = {{ x = "sum.sum" }}
dir = "total"
"#
    )
}

#[test]
fn per_item_order_and_gather_after_all() {
    let (dir, r) = run_graph(&chain("order", 5, ""), |_| {});
    let report = r.expect("run");
    assert_eq!(report.items, 5);
    let ev = recorded("order");
    for i in 0..5 {
        let pos = |e: String| {
            ev.iter()
                .position(|x| *x == e)
                .unwrap_or_else(|| panic!("missing {e}: {ev:?}"))
        };
        assert!(pos(format!("load {i}")) < pos(format!("start a {i}")));
        assert!(pos(format!("end a {i}")) < pos(format!("start b {i}")));
        assert!(
            pos(format!("end b {i}")) < pos("gather 0".to_string()),
            "gather waits for every item"
        );
    }
    // Gather sees items in order; sum of (i + 1 + 10) for i in 0..5 = 65.
    let gathered: Vec<&String> = ev.iter().filter(|e| e.starts_with("gather")).collect();
    assert_eq!(
        gathered,
        ["gather 0", "gather 1", "gather 2", "gather 3", "gather 4"]
    );
    let total = std::fs::read_to_string(dir.path().join("out/total/scene.txt")).unwrap();
    assert_eq!(total.trim(), "65");
    assert_eq!(report.files.len(), 6, "five per-item files and the total");
}

#[test]
fn independent_items_run_concurrently() {
    // Each call of `a` waits until two calls have arrived: this only
    // finishes when two items are processed at the same time.
    let (_dir, r) = run_graph(&chain("meet", 2, "meet = 2\ndevice = \"cpu\""), |o| {
        o.max_in_flight = 2
    });
    r.expect("two items must be in node `a` at the same time");
}

#[test]
fn back_pressure_bounds_items_in_flight() {
    let (_dir, r) = run_graph(&chain("bound", 12, "sleep_ms = 5"), |o| o.max_in_flight = 3);
    let report = r.expect("run");
    assert!(
        report.max_items_in_flight <= 3,
        "{}",
        report.max_items_in_flight
    );
    assert!(
        report.max_items_in_flight >= 2,
        "the bound should be used: {}",
        report.max_items_in_flight
    );
    // Loading of item k+3 waits until an earlier item finished.
    let ev = recorded("bound");
    let load6 = ev.iter().position(|e| e == "load 6").unwrap();
    let done = ev[..load6]
        .iter()
        .filter(|e| e.starts_with("end b"))
        .count();
    assert!(
        done > 6 - 3,
        "item 6 loaded before enough items retired: {ev:?}"
    );
}

#[test]
fn memory_budget_admits_one_item_at_a_time() {
    let main = chain("mem", 4, "").replace("items = 4", "items = 4\nbytes = 1000000");
    let (_dir, r) = run_graph(&main, |o| {
        o.max_in_flight = 4;
        o.memory_budget = Some(500_000);
    });
    assert_eq!(r.expect("run").max_items_in_flight, 1);
}

#[test]
fn failure_names_node_and_item_and_keeps_outputs() {
    let (dir, r) = run_graph(&chain("fail", 6, "fail_on = 3"), |o| o.max_in_flight = 1);
    let failure = r.expect_err("must fail");
    match &failure.error {
        ExecError::Node { node, item, .. } => {
            assert_eq!(node, "a");
            assert_eq!(item.as_deref(), Some("0003"));
        }
        other => panic!("unexpected error {other}"),
    }
    assert_eq!(
        failure.error.to_string(),
        "node `a` failed on item 0003: refusing item 3"
    );
    // Items before the failure were written and are kept.
    for i in 0..3 {
        assert!(dir.path().join(format!("out/values/{i:04}.txt")).exists());
    }
    assert_eq!(failure.report.files.len(), 3);
    assert!(
        !dir.path().join("out/total").exists(),
        "the gather never ran"
    );
}

#[test]
fn panic_becomes_an_error() {
    let (_dir, r) = run_graph(&chain("panic", 3, "panic_on = 1"), |_| {});
    let failure = r.expect_err("must fail");
    assert!(
        matches!(failure.error, ExecError::Panic { .. }),
        "{}",
        failure.error
    );
    assert!(failure.error.to_string().contains("test panic on item 1"));
}

#[test]
fn resume_skips_items_with_outputs() {
    // No gather here, so finished items can be skipped entirely.
    let main = r#"
[nodes.src]
type = "test.source"
items = 4
tag = "resume"
[nodes.a]
type = "test.map"
inputs = { x = "src.n" }
tag = "resume"
[nodes.w]
type = "test.write"
inputs = { x = "a.y" }
"#;
    let dir = write_files(&[("main.toml", main)]);
    let loaded = graph::load(&dir.path().join("main.toml"), &[], &registry());
    let g = loaded.graph.unwrap();
    let mut o = ExecOptions::new(dir.path().join("out"));
    o.progress = false;
    std::fs::create_dir_all(dir.path().join("out/values")).unwrap();
    std::fs::write(dir.path().join("out/values/0001.txt"), "kept").unwrap();
    o.resume = true;
    let report = executor::run(&g, &o).unwrap();
    assert_eq!(report.items_skipped, 1);
    assert_eq!(
        std::fs::read_to_string(dir.path().join("out/values/0001.txt")).unwrap(),
        "kept"
    );
    assert!(
        !recorded("resume").contains(&"load 1".to_string()),
        "a skipped item is not even loaded"
    );
    assert_eq!(
        recorded("resume")
            .iter()
            .filter(|e| e.starts_with("load"))
            .count(),
        3
    );
}

#[test]
fn unwritable_output_dir_is_an_error() {
    let dir = write_files(&[
        ("main.toml", &chain("outdir", 1, "")),
        ("blocker", "a file"),
    ]);
    let loaded = graph::load(&dir.path().join("main.toml"), &[], &registry());
    let g = loaded.graph.unwrap();
    // A regular file where a directory must be: fails even for root.
    let mut o = ExecOptions::new(dir.path().join("blocker/out"));
    o.progress = false;
    let failure = executor::run(&g, &o).expect_err("must fail");
    assert!(
        matches!(failure.error, ExecError::OutputDir { .. }),
        "{}",
        failure.error
    );
    assert!(failure.error.to_string().contains("blocker/out"));
}

#[test]
fn gpu_capable_nodes_run_on_auto_device() {
    // test.map declares a GPU implementation: with an adapter, `auto` puts it
    // on the GPU queue thread; without one it falls back to the CPU. Either
    // way the result is the same.
    let (dir, r) = run_graph(&chain("gpu", 2, "device = \"auto\""), |_| {});
    r.expect("run");
    assert!(dir.path().join("out/total/scene.txt").exists());
}

/// A second run into an output directory another run holds refuses, naming
/// the holder; once the first is done (its lock dropped, as the OS drops it
/// when a process ends in any way) the directory is free again.
#[test]
fn a_busy_output_directory_is_refused() {
    let (dir, first) = run_graph(&chain("busy", 2, ""), |_| {});
    assert!(first.is_ok());
    let out = dir.path().join("out");
    let held = executor::lock_out_dir(&out, executor::LOCK_FILE).expect("free after the run");
    let loaded = graph::load(&dir.path().join("main.toml"), &[], &registry());
    let mut o = ExecOptions::new(&out);
    o.progress = false;
    let err = executor::run(loaded.graph.as_ref().unwrap(), &o).unwrap_err();
    match &err.error {
        ExecError::Busy { holder, .. } => {
            assert_eq!(holder, &format!("pid {}", std::process::id()))
        }
        other => panic!("expected Busy, got {other}"),
    }
    assert!(
        err.error.to_string().contains("pass another --out"),
        "{}",
        err.error
    );
    drop(held);
    assert!(executor::run(loaded.graph.as_ref().unwrap(), &o).is_ok());
}

#[test]
fn a_run_records_its_graph_status_and_timings_in_run_json() {
    use crate::executor::manifest::RunManifest;
    let (dir, r) = run_graph(&chain("manifest", 3, ""), |_| {});
    assert!(r.is_ok());
    let out = dir.path().join("out");
    let m = RunManifest::read(&out).unwrap();
    assert_eq!(
        (m.kind.as_str(), m.status.as_str(), m.items),
        ("run", "finished", 3)
    );
    assert_eq!(m.pid, std::process::id());
    assert!(m.finished.unwrap() >= m.started);
    // Every node with its parameters (typed) and every edge.
    let b = m.graph.node("b").unwrap();
    assert_eq!(b.type_name, "test.map");
    assert_eq!(b.num_param("add"), Some(10.0));
    assert_eq!(m.graph.source_of("b", "x"), Some(("a", "y")));
    let a = m.node_stats.iter().find(|s| s.id == "a").unwrap();
    assert_eq!(a.runs, 3);
    // The files written, relative to the output directory.
    assert!(m.files.iter().all(|f| f.is_relative()), "{:?}", m.files);
    assert!(!m.files.is_empty());

    // A failing run is recorded as failed, with its error.
    let (dir, r) = run_graph(&chain("manifest-fail", 3, "fail_on = 1"), |_| {});
    assert!(r.is_err());
    let m = RunManifest::read(&dir.path().join("out")).unwrap();
    assert_eq!(m.status, "failed");
    assert!(m.error.unwrap().contains("`a`"));
}

#[test]
fn graph_report_false_is_read_and_a_wrong_type_refused() {
    let plain = chain("noreport", 1, "");
    let dir = write_files(&[("main.toml", plain.as_str())]);
    let loaded = graph::load(&dir.path().join("main.toml"), &[], &registry());
    assert!(loaded.graph.unwrap().report, "report defaults to true");
    let text = format!("[graph]\nname = \"g\"\nreport = false\n{plain}");
    let dir = write_files(&[("main.toml", text.as_str())]);
    let loaded = graph::load(&dir.path().join("main.toml"), &[], &registry());
    assert!(!loaded.graph.unwrap().report);
    let bad = text.replace("report = false", "report = \"no\"");
    let dir = write_files(&[("main.toml", bad.as_str())]);
    let loaded = graph::load(&dir.path().join("main.toml"), &[], &registry());
    assert!(loaded.graph.is_none());
    assert!(
        loaded
            .diagnostics
            .render(&loaded.sources, false)
            .contains("graph.report")
    );
}
