//! Training curves: one JSON object per line (`curves.jsonl`), the same as CSV (`curves.csv`)
//! and a PNG drawn at the end (`curves.png`: losses on top, validation SR/SPL below).
//!
//! The PNG is drawn without text (the pure-Rust bitmap backend has no font); x is the
//! iteration. Top panel, from 0 to the largest loss: total loss black, IL loss blue, RL loss
//! red. Bottom panel, 0 to 1 with grey lines every 0.2: val_seen SR green, val_seen SPL light
//! green, another selection split's (e.g. `val_relayout`) SR blue and SPL light blue,
//! val_unseen SR orange, val_unseen SPL brown, train SR grey.

use std::io::Write;
use std::path::Path;

use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

/// One logged point.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Iterations completed.
    pub iteration: usize,
    /// Episodes trained on so far.
    pub episodes: usize,
    /// Learning rate of the last iteration.
    pub learning_rate: f64,
    /// Mean total loss since the last point.
    pub loss: f64,
    /// Mean imitation loss since the last point (when used).
    pub il_loss: Option<f64>,
    /// Mean RL loss since the last point (when used).
    pub rl_loss: Option<f64>,
    /// Success rate of the sampled training walks since the last point.
    pub train_sr: Option<f64>,
    /// Training episodes per second since the last point.
    pub episodes_per_second: f64,
    /// Mean global gradient norm (before clipping) since the last point.
    #[serde(default)]
    pub grad_norm: Option<f64>,
    /// val_seen SR (evaluation points only).
    pub val_seen_sr: Option<f64>,
    /// val_seen SPL.
    pub val_seen_spl: Option<f64>,
    /// val_unseen SR.
    pub val_unseen_sr: Option<f64>,
    /// val_unseen SPL.
    pub val_unseen_spl: Option<f64>,
    /// SR on the selection split when it is not val_seen (e.g. a held-out re-laid variant,
    /// `val_relayout`); absent from curves written before it existed.
    #[serde(default)]
    pub selection_sr: Option<f64>,
    /// SPL on that selection split.
    #[serde(default)]
    pub selection_spl: Option<f64>,
}

const CSV_HEADER: &str = "iteration,episodes,learning_rate,loss,il_loss,rl_loss,train_sr,episodes_per_second,grad_norm,val_seen_sr,val_seen_spl,val_unseen_sr,val_unseen_spl,selection_sr,selection_spl";

fn opt(v: Option<f64>) -> String {
    v.map(|x| format!("{x}")).unwrap_or_default()
}

impl CurvePoint {
    /// The point as a CSV row (empty cells for missing values).
    pub fn csv_row(&self) -> String {
        format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            self.iteration,
            self.episodes,
            self.learning_rate,
            self.loss,
            opt(self.il_loss),
            opt(self.rl_loss),
            opt(self.train_sr),
            self.episodes_per_second,
            opt(self.grad_norm),
            opt(self.val_seen_sr),
            opt(self.val_seen_spl),
            opt(self.val_unseen_sr),
            opt(self.val_unseen_spl),
            opt(self.selection_sr),
            opt(self.selection_spl)
        )
    }
}

/// Appends a point to a JSONL file.
pub fn append_jsonl(path: &Path, point: &CurvePoint) -> Result<()> {
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|e| TrainError::io(path, e))?;
    let line = serde_json::to_string(point).map_err(|e| TrainError::Curves(e.to_string()))?;
    writeln!(f, "{line}").map_err(|e| TrainError::io(path, e))
}

/// Reads every point of a JSONL file.
pub fn read_jsonl(path: &Path) -> Result<Vec<CurvePoint>> {
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l)
                .map_err(|e| TrainError::Curves(format!("{} line {}: {e}", path.display(), i + 1)))
        })
        .collect()
}

/// Writes the points as CSV.
pub fn write_csv(path: &Path, points: &[CurvePoint]) -> Result<()> {
    let mut text = String::from(CSV_HEADER);
    text.push('\n');
    for p in points {
        text.push_str(&p.csv_row());
        text.push('\n');
    }
    std::fs::write(path, text).map_err(|e| TrainError::io(path, e))
}

fn series(points: &[CurvePoint], f: impl Fn(&CurvePoint) -> Option<f64>) -> Vec<(f64, f64)> {
    points
        .iter()
        .filter_map(|p| {
            f(p).filter(|v| v.is_finite())
                .map(|v| (p.iteration as f64, v))
        })
        .collect()
}

fn plot_err(e: impl std::fmt::Display) -> TrainError {
    TrainError::Curves(format!("drawing the plot: {e}"))
}

/// Draws the curves as a 900 x 700 PNG.
pub fn plot_png(path: &Path, points: &[CurvePoint]) -> Result<()> {
    let root = BitMapBackend::new(path, (900, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    let (top, bottom) = root.split_vertically(350);
    let x_max = points.iter().map(|p| p.iteration).max().unwrap_or(1).max(1) as f64;
    let losses = [
        (series(points, |p| Some(p.loss)), BLACK),
        (series(points, |p| p.il_loss), BLUE),
        (series(points, |p| p.rl_loss), RED),
    ];
    let (lo, hi) = losses
        .iter()
        .flat_map(|(s, _)| s.iter().map(|(_, y)| *y))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| {
            (a.min(y), b.max(y))
        });
    let (lo, hi) = if lo.is_finite() && hi > lo {
        (lo.min(0.0), hi)
    } else {
        (0.0, 1.0)
    };
    let mut chart = ChartBuilder::on(&top)
        .margin(15)
        .build_cartesian_2d(0f64..x_max, lo..hi * 1.05)
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_labels(0)
        .y_labels(0)
        .draw()
        .map_err(plot_err)?;
    for (s, colour) in losses {
        if !s.is_empty() {
            chart
                .draw_series(LineSeries::new(s, colour.stroke_width(2)))
                .map_err(plot_err)?;
        }
    }
    let mut chart = ChartBuilder::on(&bottom)
        .margin(15)
        .build_cartesian_2d(0f64..x_max, 0f64..1f64)
        .map_err(plot_err)?;
    chart
        .configure_mesh()
        .x_labels(0)
        .y_labels(0)
        .draw()
        .map_err(plot_err)?;
    // Grid lines at SR/SPL = 0.2, 0.4, 0.6, 0.8 and a frame (no text backend for labels).
    for k in 1..5 {
        let y = k as f64 * 0.2;
        chart
            .draw_series(LineSeries::new(
                [(0.0, y), (x_max, y)],
                RGBColor(225, 225, 225).stroke_width(1),
            ))
            .map_err(plot_err)?;
    }
    let metrics = [
        (series(points, |p| p.val_seen_sr), RGBColor(0, 150, 0)),
        (series(points, |p| p.val_seen_spl), RGBColor(120, 210, 120)),
        (series(points, |p| p.selection_sr), RGBColor(0, 90, 200)),
        (series(points, |p| p.selection_spl), RGBColor(120, 170, 240)),
        (series(points, |p| p.val_unseen_sr), RGBColor(240, 140, 0)),
        (series(points, |p| p.val_unseen_spl), RGBColor(140, 80, 20)),
        (series(points, |p| p.train_sr), RGBColor(150, 150, 150)),
    ];
    for (s, colour) in metrics {
        if !s.is_empty() {
            chart
                .draw_series(LineSeries::new(s, colour.stroke_width(2)))
                .map_err(plot_err)?;
        }
    }
    for area in [&top, &bottom] {
        let (w, h) = area.dim_in_pixel();
        area.draw(&Rectangle::new(
            [(14, 14), (w as i32 - 15, h as i32 - 15)],
            BLACK.stroke_width(1),
        ))
        .map_err(plot_err)?;
    }
    root.present().map_err(plot_err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jsonl_round_trips_and_csv_has_empty_cells() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.jsonl");
        let a = CurvePoint {
            iteration: 1,
            loss: 2.5,
            il_loss: Some(2.5),
            ..CurvePoint::default()
        };
        let b = CurvePoint {
            iteration: 2,
            loss: 1.5,
            val_unseen_sr: Some(0.5),
            selection_spl: Some(0.25),
            ..CurvePoint::default()
        };
        append_jsonl(&path, &a).unwrap();
        append_jsonl(&path, &b).unwrap();
        let back = read_jsonl(&path).unwrap();
        assert_eq!(back, vec![a.clone(), b.clone()]);
        assert_eq!(a.csv_row(), "1,0,0,2.5,2.5,,,0,,,,,,,");
        assert!(b.csv_row().ends_with(",0.5,,,0.25"), "{}", b.csv_row());
        // a line written before the selection fields existed still reads
        let old = r#"{"iteration":3,"episodes":0,"learning_rate":0.0,"loss":1.0,"il_loss":null,"rl_loss":null,"train_sr":null,"episodes_per_second":0.0,"val_seen_sr":0.5,"val_seen_spl":null,"val_unseen_sr":null,"val_unseen_spl":null}"#;
        let old_path = dir.path().join("old.jsonl");
        std::fs::write(&old_path, old).unwrap();
        let read = read_jsonl(&old_path).unwrap();
        assert_eq!(
            (read[0].val_seen_sr, read[0].selection_sr),
            (Some(0.5), None)
        );
        let png = dir.path().join("c.png");
        plot_png(&png, &back).unwrap();
        assert!(std::fs::metadata(&png).unwrap().len() > 1000);
    }
}
