//! Graph-language tests: one snapshot per kind of validation error, plus
//! parameters, `--set`, subgraphs and "all errors at once".

use super::kit::{registry, write_files};
use crate::graph::{self, Rate};

/// Validate `main.toml` among `files`; the rendered diagnostics, with the
/// temp dir replaced by `<dir>` so snapshots are stable.
fn diagnose_with(files: &[(&str, &str)], sets: &[(&str, &str)]) -> String {
    let dir = write_files(files);
    let sets: Vec<(String, String)> = sets
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
    let loaded = graph::load(&dir.path().join("main.toml"), &sets, &registry());
    let text = loaded.diagnostics.render(&loaded.sources, false);
    let root = dir.path().display().to_string();
    text.replace(&root, "<dir>")
}

fn diagnose(main: &str) -> String {
    diagnose_with(&[("main.toml", main)], &[])
}

const OK: &str = r#"
[graph]
name = "ok"
[params]
step = 2.0
[nodes.src]
type = "test.source"
items = 3
[nodes.inc]
type = "test.map"
inputs = { x = "src.n" }
add = "${step}"
[nodes.sum]
type = "test.gather"
inputs = { x = "inc.y" }
"#;

#[test]
fn valid_graph_loads_with_rates_and_params() {
    let dir = write_files(&[("main.toml", OK)]);
    let loaded = graph::load(&dir.path().join("main.toml"), &[], &registry());
    assert!(
        !loaded.diagnostics.has_errors(),
        "{}",
        loaded.diagnostics.render(&loaded.sources, false)
    );
    let g = loaded.graph.unwrap();
    assert_eq!(g.name, "ok");
    let inc = g.nodes.iter().find(|n| n.id == "inc").unwrap();
    assert_eq!(
        inc.params.float("add").unwrap(),
        2.0,
        "${{step}} keeps its float type"
    );
    assert_eq!(inc.rate, Rate::Stream);
    assert_eq!(
        g.nodes.iter().find(|n| n.id == "sum").unwrap().rate,
        Rate::Once
    );
    // Defaults are filled in.
    assert_eq!(inc.params.str("mode").unwrap(), "fast");
}

#[test]
fn set_overrides_params() {
    let dir = write_files(&[("main.toml", OK)]);
    let sets = vec![("step".to_string(), "5".to_string())];
    let loaded = graph::load(&dir.path().join("main.toml"), &sets, &registry());
    let g = loaded.graph.expect("valid");
    let inc = g.nodes.iter().find(|n| n.id == "inc").unwrap();
    assert_eq!(
        inc.params.float("add").unwrap(),
        5.0,
        "an integer --set widens to the float default"
    );
}

#[test]
fn set_unknown_and_wrong_type() {
    insta::assert_snapshot!(diagnose_with(
        &[("main.toml", OK)],
        &[("stpe", "3"), ("step", "fast")]
    ));
}

#[test]
fn toml_syntax_error() {
    insta::assert_snapshot!(diagnose(
        "[graph]\nname = \"x\"\n[nodes.a]\ntype = \"test.source\nitems = 3\n"
    ));
}

#[test]
fn unknown_node_type_suggests() {
    insta::assert_snapshot!(diagnose("[nodes.a]\ntype = \"test.sourse\"\n"));
}

#[test]
fn unknown_parameter_suggests() {
    insta::assert_snapshot!(diagnose("[nodes.a]\ntype = \"test.source\"\nitem = 3\n"));
}

#[test]
fn missing_required_parameter() {
    insta::assert_snapshot!(diagnose("[nodes.t]\ntype = \"test.text\"\n"));
}

#[test]
fn wrong_type_parameter() {
    insta::assert_snapshot!(diagnose(
        "[nodes.a]\ntype = \"test.source\"\nitems = \"three\"\n"
    ));
}

#[test]
fn out_of_range_parameter() {
    insta::assert_snapshot!(diagnose("[nodes.a]\ntype = \"test.source\"\nitems = -4\n"));
}

#[test]
fn bad_choice_and_list_entry() {
    insta::assert_snapshot!(diagnose(
        "[nodes.a]\ntype = \"test.source\"\n[nodes.b]\ntype = \"test.map\"\ninputs = { x = \"a.n\" }\nmode = \"slwo\"\naggregation = [\"mean\", \"maxx\"]\n"
    ));
}

#[test]
fn unknown_source_node_and_port() {
    insta::assert_snapshot!(diagnose(
        "[nodes.src]\ntype = \"test.source\"\n[nodes.b]\ntype = \"test.map\"\ninputs = { x = \"scr.n\" }\n[nodes.c]\ntype = \"test.map\"\ninputs = { x = \"src.m\" }\n"
    ));
}

#[test]
fn unknown_input_port() {
    insta::assert_snapshot!(diagnose(
        "[nodes.src]\ntype = \"test.source\"\n[nodes.b]\ntype = \"test.map\"\ninputs = { x = \"src.n\", extar = \"src.n\" }\n"
    ));
}

#[test]
fn port_type_mismatch() {
    let dir = write_files(&[("data.txt", "hi")]);
    let main = "[nodes.t]\ntype = \"test.text\"\nfile = \"data.txt\"\n[nodes.b]\ntype = \"test.map\"\ninputs = { x = \"t.text\" }\n";
    std::fs::write(dir.path().join("main.toml"), main).unwrap();
    let loaded = graph::load(&dir.path().join("main.toml"), &[], &registry());
    let text = loaded
        .diagnostics
        .render(&loaded.sources, false)
        .replace(&dir.path().display().to_string(), "<dir>");
    insta::assert_snapshot!(text);
}

#[test]
fn cycle_prints_whole_path() {
    insta::assert_snapshot!(diagnose(
        "[nodes.src]\ntype = \"test.source\"\n[nodes.a]\ntype = \"test.map\"\ninputs = { x = \"c.y\", extra = \"src.n\" }\n[nodes.b]\ntype = \"test.map\"\ninputs = { x = \"a.y\" }\n[nodes.c]\ntype = \"test.map\"\ninputs = { x = \"b.y\" }\n"
    ));
}

#[test]
fn unconnected_required_input() {
    insta::assert_snapshot!(diagnose(
        "[nodes.src]\ntype = \"test.source\"\n[nodes.b]\ntype = \"test.map\"\n"
    ));
}

#[test]
fn missing_input_file() {
    insta::assert_snapshot!(diagnose(
        "[nodes.t]\ntype = \"test.text\"\nfile = \"nothere.txt\"\n"
    ));
}

#[test]
fn missing_weights_resource_and_file() {
    insta::assert_snapshot!(diagnose(
        "[weights.cer]\npath = \"missing.pth\"\n[nodes.src]\ntype = \"test.source\"\n[nodes.b]\ntype = \"test.map\"\ninputs = { x = \"src.n\" }\nweights = \"cre:module.fnet\"\n"
    ));
}

#[test]
fn unknown_param_reference() {
    insta::assert_snapshot!(diagnose(
        "[params]\nstep = 1.0\n[nodes.src]\ntype = \"test.source\"\n[nodes.b]\ntype = \"test.map\"\ninputs = { x = \"src.n\" }\nadd = \"${stpe}\"\n"
    ));
}

#[test]
fn gather_output_feeding_per_view_node() {
    insta::assert_snapshot!(diagnose(
        "[nodes.src]\ntype = \"test.source\"\n[nodes.g]\ntype = \"test.gather\"\ninputs = { x = \"src.n\" }\n[nodes.b]\ntype = \"test.map\"\ninputs = { x = \"src.n\", extra = \"g.sum\" }\n"
    ));
}

#[test]
fn five_mistakes_all_reported() {
    let text = diagnose(
        r#"[graph]
name = "five"
[nodes.src]
type = "test.source"
itmes = 3
[nodes.a]
type = "test.mapp"
[nodes.b]
type = "test.map"
inputs = { x = "sr.n" }
sleep_ms = -1
[nodes.c]
type = "test.gather"
"#,
    );
    let errors = text.matches("error").count();
    assert!(errors >= 5, "expected five errors, got:\n{text}");
    insta::assert_snapshot!(text);
}

const SUB: &str = r#"
[graph]
name = "sub"
[graph.inputs]
x = "Num"
[graph.outputs]
y = "inc.y"
[params]
step = 1.0
[nodes.inc]
type = "test.map"
inputs = { x = "input.x" }
add = "${step}"
"#;

#[test]
fn subgraph_instantiated_twice() {
    let main = r#"
[nodes.src]
type = "test.source"
[nodes.lo]
type = "graph"
file = "sub.toml"
inputs = { x = "src.n" }
[nodes.hi]
type = "graph"
file = "sub.toml"
inputs = { x = "lo.y" }
step = 10.0
[nodes.sum]
type = "test.gather"
inputs = { x = "hi.y" }
"#;
    let dir = write_files(&[("main.toml", main), ("sub.toml", SUB)]);
    let loaded = graph::load(&dir.path().join("main.toml"), &[], &registry());
    assert!(
        !loaded.diagnostics.has_errors(),
        "{}",
        loaded.diagnostics.render(&loaded.sources, false)
    );
    let g = loaded.graph.unwrap();
    let ids: Vec<&str> = g.nodes.iter().map(|n| n.id.as_str()).collect();
    assert_eq!(ids, ["src", "lo/inc", "hi/inc", "sum"]);
    let hi = &g.nodes[2];
    assert_eq!(hi.params.float("add").unwrap(), 10.0);
    assert_eq!(g.nodes[1].params.float("add").unwrap(), 1.0);
    let e = g.edges.iter().find(|e| e.to == 2).unwrap();
    assert_eq!(
        (e.from, e.from_port.as_str()),
        (1, "y"),
        "hi's input is lo's output"
    );
}

#[test]
fn subgraph_errors_point_into_the_subgraph_file() {
    let bad_sub = SUB.replace("test.map", "test.mop");
    let main = "[nodes.src]\ntype = \"test.source\"\n[nodes.lo]\ntype = \"graph\"\nfile = \"sub.toml\"\ninputs = { x = \"src.n\", z = \"src.n\" }\nstpe = 2.0\n";
    insta::assert_snapshot!(diagnose_with(
        &[("main.toml", main), ("sub.toml", &bad_sub)],
        &[]
    ));
}

#[test]
fn subgraph_file_missing_and_self_include() {
    let main = "[nodes.src]\ntype = \"test.source\"\n[nodes.lo]\ntype = \"graph\"\nfile = \"nope.toml\"\n[nodes.me]\ntype = \"graph\"\nfile = \"main.toml\"\n";
    insta::assert_snapshot!(diagnose(main));
}

/// `extends`: the base's nodes, the child's params over the base's, the
/// child's [train] entries over the base's; --set on top.
#[test]
fn extends_overrides_params_and_train() {
    let base = r#"
[graph]
name = "base"
[params]
step = 2.0
lr = 1e-3
[train]
steps = 10
lr = "${lr}"
batch = 4
[nodes.src]
type = "test.source"
items = 3
[nodes.inc]
type = "test.map"
inputs = { x = "src.n" }
add = "${step}"
"#;
    let child = r#"
[graph]
name = "variant"
extends = "base.toml"
[params]
step = 7.0
[train]
steps = 20
"#;
    let dir = write_files(&[("base.toml", base), ("main.toml", child)]);
    let sets = vec![("lr".to_string(), "0.5".to_string())];
    let loaded = graph::load(&dir.path().join("main.toml"), &sets, &registry());
    let g = loaded
        .graph
        .unwrap_or_else(|| panic!("{}", loaded.diagnostics.render(&loaded.sources, false)));
    assert_eq!(g.name, "variant");
    let inc = g.nodes.iter().find(|n| n.id == "inc").unwrap();
    assert_eq!(inc.params.float("add").unwrap(), 7.0);
    let t = g.train.expect("[train] kept");
    let train = crate::train::TrainLoop::from_params(&t).unwrap();
    assert_eq!((train.steps, train.batch), (20, 4));
    assert_eq!(t.float("lr").unwrap(), 0.5);
}

#[test]
fn extends_errors() {
    let text = diagnose_with(&[("main.toml", "[graph]\nextends = \"main.toml\"\n")], &[]);
    assert!(text.contains("`extends` cycle"), "{text}");
    let text = diagnose_with(
        &[
            ("base.toml", OK),
            (
                "main.toml",
                "[graph]\nextends = \"base.toml\"\n[params]\nstpe = 1.0\n[nodes.x]\ntype = \"test.source\"\n",
            ),
        ],
        &[],
    );
    assert!(text.contains("may not declare nodes"), "{text}");
    assert!(text.contains("unknown parameter `stpe`"), "{text}");
    assert!(text.contains("did you mean `step`?"), "{text}");
    let text = diagnose_with(&[("main.toml", "[graph]\nextends = \"gone.toml\"\n")], &[]);
    assert!(text.contains("cannot read graph file"), "{text}");
}

#[test]
fn train_table_is_checked() {
    let text = diagnose(&format!(
        "{OK}\n[train]\nsteps = 0\nlr = -1.0\nseed = \"x\"\nbacth = 2\n"
    ));
    for want in [
        "[train]: parameter `steps` = 0 is out of range [1, 1e12]",
        "[train]: parameter `lr` = -1 is out of range [1e-12, 10]",
        "[train]: parameter `seed` expects an integer, found a string",
        "unknown key `bacth` in [train]",
        "did you mean `batch`?",
    ] {
        assert!(text.contains(want), "missing {want:?} in:\n{text}");
    }
    // The trainer's own rules, at the value.
    let text = diagnose(&format!("{OK}\n[train]\nlr = 2.0\n"));
    assert!(
        text.contains("[train] `lr`: a test trainer takes lr <= 1"),
        "{text}"
    );
}
