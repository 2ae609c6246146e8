//! Diagnostics for people: every validation problem carries the file, the
//! byte span (rendered as line:column with the source line), the node and
//! port, and a suggestion where one exists.

use std::ops::Range;
use std::path::{Path, PathBuf};

use codespan_reporting::diagnostic::{Diagnostic as CsDiagnostic, Label};
use codespan_reporting::files::SimpleFiles;
use codespan_reporting::term;

/// Index of a file in a [`SourceMap`].
pub type FileId = usize;

/// The text of every graph file read during validation.
#[derive(Default)]
pub struct SourceMap {
    files: SimpleFiles<String, String>,
    paths: Vec<PathBuf>,
}

impl SourceMap {
    pub fn new() -> Self {
        Self::default()
    }

    /// Add a file. `display` is how the path is shown in messages.
    pub fn add(&mut self, path: &Path, text: String) -> FileId {
        self.paths.push(path.to_path_buf());
        self.files.add(display_path(path), text)
    }

    pub fn text(&self, id: FileId) -> &str {
        self.files
            .get(id)
            .map(|f| f.source().as_str())
            .unwrap_or("")
    }

    pub fn path(&self, id: FileId) -> &Path {
        &self.paths[id]
    }

    /// 1-based (line, column) of a byte offset.
    pub fn line_col(&self, id: FileId, offset: usize) -> (usize, usize) {
        let text = self.text(id);
        let offset = offset.min(text.len());
        let before = &text[..offset];
        let line = before.matches('\n').count() + 1;
        let col = before
            .rsplit('\n')
            .next()
            .map(|l| l.chars().count())
            .unwrap_or(0)
            + 1;
        (line, col)
    }
}

/// Paths are shown relative to the working directory when below it.
fn display_path(path: &Path) -> String {
    if let Ok(cwd) = std::env::current_dir()
        && let Ok(rel) = path.strip_prefix(&cwd)
    {
        return rel.display().to_string();
    }
    path.display().to_string()
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Severity {
    Error,
    Warning,
}

#[derive(Clone, Debug)]
pub struct Diagnostic {
    pub severity: Severity,
    pub message: String,
    /// Where: a file and byte range (none for problems outside any file,
    /// such as an unknown `--set` key).
    pub location: Option<(FileId, Range<usize>)>,
    /// Short text under the caret.
    pub label: String,
    pub notes: Vec<String>,
}

/// The candidate closest to `name`, when one is close enough to be a typo.
pub fn suggest<'a>(name: &str, candidates: impl IntoIterator<Item = &'a str>) -> Option<String> {
    let mut best: Option<(f64, &str)> = None;
    for c in candidates {
        // Jaro-Winkler catches shared prefixes; edit distance catches
        // transpositions in short names (`cre` for `cer`).
        let edits = strsim::damerau_levenshtein(name, c);
        let close = edits <= (name.len().max(c.len()) / 3).max(1);
        let score = strsim::jaro_winkler(name, c).max(if close { 0.81 } else { 0.0 });
        if score > 0.8 && best.is_none_or(|(s, _)| score > s) {
            best = Some((score, c));
        }
    }
    best.map(|(_, c)| c.to_string())
}

impl Diagnostic {
    pub fn error(message: impl Into<String>) -> Self {
        Diagnostic {
            severity: Severity::Error,
            message: message.into(),
            location: None,
            label: String::new(),
            notes: vec![],
        }
    }
    pub fn warning(message: impl Into<String>) -> Self {
        Diagnostic {
            severity: Severity::Warning,
            ..Self::error(message)
        }
    }
    pub fn at(mut self, file: FileId, span: Range<usize>) -> Self {
        self.location = Some((file, span));
        self
    }
    pub fn at_opt(self, loc: Option<(FileId, Range<usize>)>) -> Self {
        match loc {
            Some((f, s)) => self.at(f, s),
            None => self,
        }
    }
    pub fn label(mut self, l: impl Into<String>) -> Self {
        self.label = l.into();
        self
    }
    pub fn note(mut self, n: impl Into<String>) -> Self {
        self.notes.push(n.into());
        self
    }
    /// Add "did you mean `x`?" when a candidate is close to `name`.
    pub fn did_you_mean(self, name: &str, candidates: &[&str]) -> Self {
        match suggest(name, candidates.iter().copied()) {
            Some(s) => self.help(format!("did you mean `{s}`?")),
            None => self,
        }
    }

    pub fn help(self, h: impl Into<String>) -> Self {
        let h = h.into();
        self.note(format!("help: {h}"))
    }
}

/// A sorted collection of diagnostics.
#[derive(Default, Debug, Clone)]
pub struct Diagnostics {
    pub items: Vec<Diagnostic>,
}

impl Diagnostics {
    pub fn push(&mut self, d: Diagnostic) {
        self.items.push(d);
    }
    pub fn has_errors(&self) -> bool {
        self.items.iter().any(|d| d.severity == Severity::Error)
    }
    pub fn error_count(&self) -> usize {
        self.items
            .iter()
            .filter(|d| d.severity == Severity::Error)
            .count()
    }
    /// Sort by file, then position, errors before warnings at one place.
    pub fn sort(&mut self) {
        self.items.sort_by(|a, b| {
            let ka = a
                .location
                .as_ref()
                .map(|(f, s)| (*f, s.start))
                .unwrap_or((usize::MAX, 0));
            let kb = b
                .location
                .as_ref()
                .map(|(f, s)| (*f, s.start))
                .unwrap_or((usize::MAX, 0));
            ka.cmp(&kb)
                .then(a.severity.cmp(&b.severity))
                .then(a.message.cmp(&b.message))
        });
        self.items
            .dedup_by(|a, b| a.message == b.message && a.location == b.location);
    }

    /// Render every diagnostic as text (`color`: ANSI colours for a terminal).
    pub fn render(&self, sources: &SourceMap, color: bool) -> String {
        let mut out = Vec::new();
        for d in &self.items {
            render_one(d, sources, color, &mut out);
        }
        String::from_utf8_lossy(&out).into_owned()
    }
}

fn render_one(d: &Diagnostic, sources: &SourceMap, color: bool, out: &mut Vec<u8>) {
    let mut cs = match d.severity {
        Severity::Error => CsDiagnostic::error(),
        Severity::Warning => CsDiagnostic::warning(),
    }
    .with_message(&d.message)
    .with_notes(d.notes.clone());
    if let Some((file, span)) = &d.location {
        cs = cs.with_labels(vec![
            Label::primary(*file, span.clone()).with_message(&d.label),
        ]);
    }
    let config = term::Config::default();
    let result = if color {
        let mut w = term::termcolor::Ansi::new(&mut *out);
        term::emit_to_write_style(&mut w, &config, &sources.files, &cs)
    } else {
        let mut w = term::termcolor::NoColor::new(&mut *out);
        term::emit_to_write_style(&mut w, &config, &sources.files, &cs)
    };
    if result.is_err() {
        // Rendering failed (span outside the file): fall back to plain text
        // so the message is never lost.
        out.extend_from_slice(format!("error: {}\n", d.message).as_bytes());
    }
}
