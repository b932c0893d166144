//! Room-to-Room (R2R) episode files: loading, validation against the graphs, writing.
//!
//! An R2R file is a JSON array of paths; each path has several instructions and becomes one
//! [`Episode`] per instruction, with the instruction id `<path_id>_<k>` as the R2R evaluation uses.

use std::collections::HashSet;
use std::io::Write;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::data::{read_maybe_gz, resolve_maybe_gz};
use crate::error::{EnvError, Result};
use crate::graph::{Connectivity, ScanGraph};

/// One entry of an R2R JSON file, field for field (also used to write R2R files).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct R2rPath {
    /// Length of the path in metres as stated by the file (absent in test-style files).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub distance: Option<f64>,
    /// Matterport3D scan id.
    pub scan: String,
    /// Path id; instruction `k` of the path has the id `<path_id>_<k>`.
    pub path_id: i64,
    /// Viewpoint ids from start to goal (test-style files give only the start).
    pub path: Vec<String>,
    /// Initial absolute heading of the agent in radians.
    pub heading: f64,
    /// Natural-language instructions describing the path.
    pub instructions: Vec<String>,
}

/// One instruction to follow: an R2R path with one of its instructions.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// `<path_id>_<k>`.
    pub instr_id: String,
    /// The R2R path id.
    pub path_id: i64,
    /// Matterport3D scan id.
    pub scan: String,
    /// Reference path, viewpoint ids from start to goal (only the start in test-style files).
    pub path: Vec<String>,
    /// Initial absolute heading in radians.
    pub heading: f64,
    /// The instruction text.
    pub instruction: String,
    /// The path length stated in the file (graph distances are authoritative).
    pub distance: Option<f64>,
}

impl Episode {
    /// The start viewpoint id.
    pub fn start(&self) -> &str {
        // validated non-empty by the loader
        self.path.first().map(String::as_str).unwrap_or("")
    }

    /// The goal viewpoint id; `None` for test-style entries whose path holds only the start.
    pub fn goal(&self) -> Option<&str> {
        if self.path.len() >= 2 {
            self.path.last().map(String::as_str)
        } else {
            None
        }
    }

    /// The reference path as indices into `graph` (`None` if a viewpoint is not in it).
    pub fn path_indices(&self, graph: &ScanGraph) -> Option<Vec<usize>> {
        self.path.iter().map(|id| graph.index_of(id)).collect()
    }
}

/// Loads and validates an R2R file (`.json` or `.json.gz`; a missing `x.json` falls back to
/// `x.json.gz`).
pub fn load_r2r(path: &Path, conn: &Connectivity) -> Result<Vec<Episode>> {
    let json = read_maybe_gz(path)?;
    let name = resolve_maybe_gz(path).display().to_string();
    parse_r2r(&name, &json, conn)
}

/// Parses the R2R entries of a document without validating them against the graphs.
pub fn parse_r2r_paths(name: &str, json: &str) -> Result<Vec<R2rPath>> {
    let values: Vec<serde_json::Value> =
        serde_json::from_str(json).map_err(|source| EnvError::Json {
            what: name.to_string(),
            source,
        })?;
    values
        .into_iter()
        .enumerate()
        .map(|(i, v)| {
            let path_id = v.get("path_id").and_then(serde_json::Value::as_i64);
            serde_json::from_value::<R2rPath>(v).map_err(|source| match path_id {
                Some(id) => EnvError::Episode {
                    file: name.to_string(),
                    path_id: id,
                    message: format!("malformed entry: {source}"),
                },
                None => EnvError::Json {
                    what: format!("{name}: entry {i}"),
                    source,
                },
            })
        })
        .collect()
}

/// Parses and validates an R2R document; `name` is used in error messages.
///
/// Checks per entry: the scan is loaded, the path is not empty, every viewpoint is an included
/// viewpoint of the scan, consecutive viewpoints are joined by an edge, the heading is finite,
/// there is at least one instruction, and no `path_id` repeats.
pub fn parse_r2r(name: &str, json: &str, conn: &Connectivity) -> Result<Vec<Episode>> {
    let paths = parse_r2r_paths(name, json)?;
    let mut seen = HashSet::with_capacity(paths.len());
    let mut episodes = Vec::with_capacity(paths.len() * 3);
    for p in paths {
        let err = |message: String| EnvError::Episode {
            file: name.to_string(),
            path_id: p.path_id,
            message,
        };
        if !seen.insert(p.path_id) {
            return Err(err("path_id appears more than once".into()));
        }
        validate_path(&p, conn).map_err(err)?;
        for (k, instruction) in p.instructions.iter().enumerate() {
            episodes.push(Episode {
                instr_id: format!("{}_{k}", p.path_id),
                path_id: p.path_id,
                scan: p.scan.clone(),
                path: p.path.clone(),
                heading: p.heading,
                instruction: instruction.clone(),
                distance: p.distance,
            });
        }
    }
    Ok(episodes)
}

/// The validation of one entry; the message names the offending id.
fn validate_path(p: &R2rPath, conn: &Connectivity) -> std::result::Result<(), String> {
    let graph = conn.get(&p.scan).map_err(|e| e.to_string())?;
    if p.path.is_empty() {
        return Err("empty path (expected at least the start viewpoint)".into());
    }
    let mut prev: Option<(usize, &str)> = None;
    for id in &p.path {
        let i = graph
            .index_of(id)
            .ok_or_else(|| format!("unknown viewpoint '{id}' in scan '{}'", p.scan))?;
        if let Some((j, prev_id)) = prev {
            if !graph.has_edge(j, i) {
                return Err(format!(
                    "path is not a walk on the graph of scan '{}': no edge from '{prev_id}' to '{id}'",
                    p.scan
                ));
            }
        }
        prev = Some((i, id));
    }
    if !p.heading.is_finite() {
        return Err(format!("heading is {}, expected a finite angle", p.heading));
    }
    if p.instructions.is_empty() {
        return Err("no instructions".into());
    }
    Ok(())
}

/// Writes R2R entries as JSON (gzipped when `path` ends in `.gz`).
pub fn write_r2r(path: &Path, paths: &[R2rPath]) -> Result<()> {
    write_json(path, &paths)
}

/// Writes any serialisable value as JSON, gzipped when `path` ends in `.gz`.
pub(crate) fn write_json<T: Serialize + ?Sized>(path: &Path, value: &T) -> Result<()> {
    let io = |e: std::io::Error| EnvError::io(path, e);
    let file = std::fs::File::create(path).map_err(io)?;
    let mut out = std::io::BufWriter::new(file);
    let to_io = |e: serde_json::Error| std::io::Error::other(e);
    if path.extension().is_some_and(|e| e == "gz") {
        let mut gz = flate2::write::GzEncoder::new(out, flate2::Compression::default());
        serde_json::to_writer(&mut gz, value)
            .map_err(to_io)
            .map_err(io)?;
        gz.finish().map_err(io)?.flush().map_err(io)?;
    } else {
        serde_json::to_writer(&mut out, value)
            .map_err(to_io)
            .map_err(io)?;
        out.flush().map_err(io)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::{connectivity_json, ScanGraph};

    fn conn() -> Connectivity {
        let json = connectivity_json(
            &["a", "b", "c"],
            &[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]],
            &[(0, 1), (1, 2)],
        );
        Connectivity::from_graphs([ScanGraph::from_connectivity_json("s", &json).unwrap()])
    }

    fn entry(path: &str) -> String {
        format!(
            r#"[{{"distance": 2.0, "scan": "s", "path_id": 7, "path": {path}, "heading": 0.5,
                 "instructions": ["go", "walk"]}}]"#
        )
    }

    #[test]
    fn one_episode_per_instruction() {
        let eps = parse_r2r("f.json", &entry(r#"["a","b","c"]"#), &conn()).unwrap();
        assert_eq!(eps.len(), 2);
        assert_eq!(eps[0].instr_id, "7_0");
        assert_eq!(eps[1].instr_id, "7_1");
        assert_eq!(eps[1].instruction, "walk");
        assert_eq!(eps[0].start(), "a");
        assert_eq!(eps[0].goal(), Some("c"));
        assert_eq!(eps[0].distance, Some(2.0));
    }

    #[test]
    fn test_style_entries_have_no_goal() {
        let json = r#"[{"scan": "s", "path_id": 3, "path": ["b"], "heading": 0.0, "instructions": ["x"]}]"#;
        let eps = parse_r2r("test.json", json, &conn()).unwrap();
        assert_eq!(eps[0].goal(), None);
        assert_eq!(eps[0].start(), "b");
        assert_eq!(eps[0].distance, None);
    }

    fn error_of(json: &str) -> String {
        parse_r2r("bad.json", json, &conn())
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn validation_errors_name_file_path_and_id() {
        let e = error_of(&entry(r#"["a","zz","c"]"#));
        assert!(
            e.contains("bad.json") && e.contains("path_id 7") && e.contains("'zz'"),
            "{e}"
        );
        let e = error_of(&entry(r#"[]"#));
        assert!(e.contains("path_id 7") && e.contains("empty path"), "{e}");
        let e = error_of(&entry(r#"["a","c"]"#));
        assert!(
            e.contains("not a walk") && e.contains("'a'") && e.contains("'c'"),
            "{e}"
        );
        let e = error_of(&entry(r#"["a","b"]"#).replace("\"s\"", "\"nowhere\""));
        assert!(e.contains("path_id 7") && e.contains("'nowhere'"), "{e}");
        let e = error_of(r#"[{"scan": "s", "path_id": 9, "heading": 0.0, "instructions": []}]"#);
        assert!(e.contains("path_id 9") && e.contains("path"), "{e}");
        let e = error_of("{not json");
        assert!(e.contains("bad.json"), "{e}");
        let one =
            r#"{"scan": "s", "path_id": 4, "path": ["a"], "heading": 0.0, "instructions": ["x"]}"#;
        let e = error_of(&format!("[{one}, {one}]"));
        assert!(e.contains("more than once"), "{e}");
    }

    #[test]
    fn write_and_reload_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let paths = parse_r2r_paths("f", &entry(r#"["a","b"]"#)).unwrap();
        for name in ["out.json", "out.json.gz"] {
            let file = dir.path().join(name);
            write_r2r(&file, &paths).unwrap();
            let eps = load_r2r(&file, &conn()).unwrap();
            assert_eq!(eps.len(), 2);
            assert_eq!(eps[0].path, vec!["a", "b"]);
            assert_eq!(
                parse_r2r_paths("g", &read_maybe_gz(&file).unwrap()).unwrap(),
                paths
            );
        }
    }
}
