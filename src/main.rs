//! The `mvsflow` command line: run, validate and inspect node graphs.

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use mvsflow_core::executor::{self, ExecOptions};
use mvsflow_core::{Registry, graph, output, registry};

#[derive(Parser)]
#[command(
    name = "mvsflow",
    version,
    about = "Learned multi-view stereo as declarative node graphs"
)]
struct Cli {
    /// More log output (-v: info, -vv: debug, -vvv: trace). RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    /// Load node types from a plugin library (repeatable); see "Writing a plugin".
    #[arg(long = "plugin", value_name = "LIB", global = true)]
    plugins: Vec<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Validate a graph, then run it.
    Run {
        /// The graph file.
        graph: PathBuf,
        /// Override a graph parameter: `--set name=value` (repeatable).
        #[arg(long = "set", value_name = "NAME=VALUE", value_parser = parse_set)]
        sets: Vec<(String, String)>,
        /// Output directory (default: out/<graph name>/).
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// Skip items whose outputs already exist.
        #[arg(long)]
        resume: bool,
        /// Bound on memory held by items in flight, e.g. 512M, 4G.
        #[arg(long, value_name = "SIZE", value_parser = parse_bytes)]
        memory_budget: Option<u64>,
        /// Most views in flight at once.
        #[arg(long, default_value_t = 4, value_name = "N")]
        max_in_flight: usize,
        /// CPU worker threads (default: one per core).
        #[arg(long, value_name = "N", default_value_t = 0)]
        threads: usize,
        /// Never draw progress bars.
        #[arg(long)]
        no_progress: bool,
    },
    /// Check a graph and print every problem with its location.
    Validate {
        graph: PathBuf,
        #[arg(long = "set", value_name = "NAME=VALUE", value_parser = parse_set)]
        sets: Vec<(String, String)>,
    },
    /// List node types with their ports and parameters.
    Nodes {
        /// Only this node type.
        name: Option<String>,
        /// Print JSON instead of a table.
        #[arg(long, conflicts_with = "markdown")]
        json: bool,
        /// Print Markdown (the README's node reference).
        #[arg(long)]
        markdown: bool,
    },
}

fn parse_set(s: &str) -> Result<(String, String), String> {
    match s.split_once('=') {
        Some((k, v)) if !k.trim().is_empty() => Ok((k.trim().to_string(), v.to_string())),
        _ => Err(format!("expected NAME=VALUE, found `{s}`")),
    }
}

/// `512M`, `4G`, `1.5GB`, `2GiB`, or plain bytes.
fn parse_bytes(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let x: f64 = num
        .parse()
        .map_err(|_| format!("expected a size like 512M or 4G, found `{s}`"))?;
    let mult = match unit.trim().to_ascii_uppercase().as_str() {
        "" | "B" => 1.0,
        "K" | "KB" => 1e3,
        "KIB" => 1024.0,
        "M" | "MB" => 1e6,
        "MIB" => 1024.0 * 1024.0,
        "G" | "GB" => 1e9,
        "GIB" => 1024.0 * 1024.0 * 1024.0,
        "T" | "TB" => 1e12,
        other => {
            return Err(format!(
                "unknown size unit `{other}` in `{s}` (use K, M, G or T)"
            ));
        }
    };
    Ok((x * mult) as u64)
}

/// The `--plugin` libraries, loaded into every registry a command uses.
static PLUGINS: std::sync::OnceLock<Vec<PathBuf>> = std::sync::OnceLock::new();

/// The built-in nodes and those of `--plugin` libraries. A plugin that
/// cannot be loaded ends the command (exit status 1) before anything runs.
fn registry() -> Registry {
    let mut reg = mvsflow_nodes::builtin_registry();
    for path in PLUGINS.get().into_iter().flatten() {
        if let Err(e) = mvsflow_core::plugin::load_plugin(&mut reg, path) {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    }
    reg
}

fn init_logging(verbose: u8) {
    let default = match verbose {
        0 => "warn",
        1 => "info",
        2 => "debug",
        _ => "trace",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .init();
}

/// Validate; on errors print them all and return `None`.
fn load(path: &Path, sets: &[(String, String)], reg: &Registry) -> Option<graph::Graph> {
    let loaded = graph::load(path, sets, reg);
    let color = std::io::stderr().is_terminal();
    if !loaded.diagnostics.items.is_empty() {
        eprint!("{}", loaded.diagnostics.render(&loaded.sources, color));
    }
    if loaded.graph.is_none() {
        let n = loaded.diagnostics.error_count();
        eprintln!(
            "{}: {n} error{}",
            path.display(),
            if n == 1 { "" } else { "s" }
        );
    }
    loaded.graph
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    init_logging(cli.verbose);
    let _ = PLUGINS.set(cli.plugins.clone());
    match cli.command {
        Command::Validate { graph, sets } => match load(&graph, &sets, &registry()) {
            Some(_) => {
                println!("ok");
                ExitCode::SUCCESS
            }
            None => ExitCode::FAILURE,
        },
        Command::Nodes {
            name,
            json,
            markdown,
        } => nodes(name.as_deref(), json, markdown),
        Command::Run {
            graph,
            sets,
            out,
            resume,
            memory_budget,
            max_in_flight,
            threads,
            no_progress,
        } => {
            let Some(g) = load(&graph, &sets, &registry()) else {
                return ExitCode::FAILURE;
            };
            let out_dir = out.unwrap_or_else(|| Path::new("out").join(&g.name));
            let opts = ExecOptions {
                out_dir: out_dir.clone(),
                threads,
                max_in_flight,
                memory_budget,
                resume,
                progress: !no_progress,
            };
            match executor::run(&g, &opts) {
                Ok(report) => {
                    let skipped = if report.items_skipped > 0 {
                        format!(", {} skipped by --resume", report.items_skipped)
                    } else {
                        String::new()
                    };
                    println!(
                        "{}: {} view{}{skipped}; wrote {} file{} to {}/",
                        g.name,
                        report.items,
                        if report.items == 1 { "" } else { "s" },
                        report.files.len(),
                        if report.files.len() == 1 { "" } else { "s" },
                        out_dir.display()
                    );
                    print!("{}", output::summarize(&out_dir, &report.files));
                    ExitCode::SUCCESS
                }
                Err(failure) => {
                    eprintln!("error: {}", error_chain(&failure.error));
                    let n = failure.report.files.len();
                    if n > 0 {
                        eprintln!(
                            "kept {n} file{} already written in {}/:",
                            if n == 1 { "" } else { "s" },
                            out_dir.display()
                        );
                        eprint!("{}", output::summarize(&out_dir, &failure.report.files));
                    }
                    ExitCode::FAILURE
                }
            }
        }
    }
}

/// An error and its causes on one line: `a: b: c`, without repeating a
/// cause that the message already contains.
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        let s = c.to_string();
        if !text.contains(&s) {
            text.push_str(": ");
            text.push_str(&s);
        }
        cur = c.source();
    }
    text
}

fn nodes(name: Option<&str>, json: bool, markdown: bool) -> ExitCode {
    let reg = registry();
    let descs: Vec<_> = match name {
        Some(n) => match reg.get(n) {
            Some(r) => vec![r.descriptor.clone()],
            None => {
                let names: Vec<&str> = reg.names().collect();
                eprintln!("error: unknown node type `{n}`");
                if let Some(s) = graph::suggest(n, names.iter().copied()) {
                    eprintln!("help: did you mean `{s}`?");
                }
                return ExitCode::FAILURE;
            }
        },
        None => reg.descriptors().cloned().collect(),
    };
    if json {
        match serde_json::to_string_pretty(&descs) {
            Ok(s) => println!("{s}"),
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::FAILURE;
            }
        }
    } else if markdown {
        print!("{}", reg.render_markdown());
    } else {
        for d in &descs {
            println!("{}", registry::render_node_text(d));
        }
    }
    ExitCode::SUCCESS
}
