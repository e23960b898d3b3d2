//! Reports over a Parquet export, with Polars: per-run learning and memory figures as a
//! Markdown table and SVG plots. Working from the export (not the live lake) means a report
//! is reproducible from the exported snapshot alone, and the same code serves anyone who
//! only has the Parquet files.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::path::{Path, PathBuf};

use polars::prelude::*;
use serde::Serialize;

use crate::QueryError;
use crate::plot::{LinePlot, Series};

/// Smoothing of the online success curve (the paper reports online EMAs).
pub const SUCCESS_EMA_ALPHA: f64 = 0.3;

/// Per-run figures of a report.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct RunFigures {
    pub run_id: String,
    pub episodes: usize,
    pub success_rate: f64,
    pub mean_length: f64,
    /// Share of episodes whose goal came from memory (the rest from the gallery).
    pub memory_goal_share: f64,
    /// Memory entries inserted by the end of the run (memory persists across runs).
    pub memory_size_after: usize,
}

/// What a report wrote.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub runs: Vec<RunFigures>,
    pub markdown: PathBuf,
    pub plots: Vec<PathBuf>,
}

fn polars_err(e: PolarsError) -> QueryError {
    QueryError::Output(format!("report: {e}"))
}

fn read_table(export: &Path, table: &str, columns: &[&str]) -> Result<DataFrame, QueryError> {
    let path = export.join(table).join("part-00000.parquet");
    let file = std::fs::File::open(&path).map_err(|e| {
        QueryError::Output(format!(
            "report: cannot open `{}` ({e}); make the export with `alldaynav lake export`",
            path.display()
        ))
    })?;
    ParquetReader::new(file)
        .with_columns(Some(columns.iter().map(|c| c.to_string()).collect()))
        .finish()
        .map_err(polars_err)
}

/// Writes `report.md`, `success_ema.svg` and `memory_growth.svg` to `out` from the Parquet
/// export at `export`.
pub fn write_report(export: &Path, out: &Path) -> Result<Report, QueryError> {
    let io = |e: std::io::Error| QueryError::Output(format!("report: {e}"));
    std::fs::create_dir_all(out).map_err(io)?;

    let episodes =
        read_table(export, "episodes", &["run_id", "index", "success", "length", "goal_source"])?
            .sort(["run_id", "index"], SortMultipleOptions::default())
            .map_err(polars_err)?;
    let run_ids = episodes.column("run_id").map_err(polars_err)?.str().map_err(polars_err)?;
    let success = episodes.column("success").map_err(polars_err)?.bool().map_err(polars_err)?;
    let length = episodes.column("length").map_err(polars_err)?.i64().map_err(polars_err)?;
    let source = episodes.column("goal_source").map_err(polars_err)?.str().map_err(polars_err)?;

    // Online success EMA per run, in episode order.
    let mut curves: BTreeMap<String, Vec<(f64, f64)>> = BTreeMap::new();
    let mut stats: BTreeMap<String, (usize, usize, i64, usize)> = BTreeMap::new();
    for i in 0..episodes.height() {
        let run = run_ids.get(i).unwrap_or("?").to_string();
        let ok = success.get(i).unwrap_or(false);
        let curve = curves.entry(run.clone()).or_default();
        let prev = curve.last().map_or(if ok { 1.0 } else { 0.0 }, |p| p.1);
        let ema = (1.0 - SUCCESS_EMA_ALPHA) * prev + SUCCESS_EMA_ALPHA * f64::from(u8::from(ok));
        curve.push((curve.len() as f64, ema));
        let s = stats.entry(run).or_default();
        s.0 += 1;
        s.1 += usize::from(ok);
        s.2 += length.get(i).unwrap_or(0);
        s.3 += usize::from(source.get(i) == Some("memory"));
    }

    // Memory growth: cumulative inserts in decision order.
    let events =
        read_table(export, "memory_events", &["run_id", "kind", "memory_version", "event_id"])?
            .sort(["memory_version", "event_id"], SortMultipleOptions::default())
            .map_err(polars_err)?;
    let ev_run = events.column("run_id").map_err(polars_err)?.str().map_err(polars_err)?;
    let ev_kind = events.column("kind").map_err(polars_err)?.str().map_err(polars_err)?;
    let mut growth: BTreeMap<String, Vec<(f64, f64)>> = BTreeMap::new();
    let mut size_after: BTreeMap<String, usize> = BTreeMap::new();
    let mut size = 0usize;
    for i in 0..events.height() {
        let run = ev_run.get(i).unwrap_or("?").to_string();
        if ev_kind.get(i) == Some(alldaynav_schemas::MemoryEventKind::Insert.as_str()) {
            size += 1;
        }
        growth.entry(run.clone()).or_default().push((i as f64, size as f64));
        size_after.insert(run, size);
    }

    let runs: Vec<RunFigures> = stats
        .iter()
        .map(|(run, (n, ok, len, mem))| RunFigures {
            run_id: run.clone(),
            episodes: *n,
            success_rate: *ok as f64 / (*n).max(1) as f64,
            mean_length: *len as f64 / (*n).max(1) as f64,
            memory_goal_share: *mem as f64 / (*n).max(1) as f64,
            memory_size_after: size_after.get(run).copied().unwrap_or(0),
        })
        .collect();

    let mut md = String::from(
        "| run | episodes | SR | mean length | goals from memory | memory size after |\n|---|---:|---:|---:|---:|---:|\n",
    );
    for r in &runs {
        let _ = writeln!(
            md,
            "| {} | {} | {:.3} | {:.1} | {:.2} | {} |",
            r.run_id,
            r.episodes,
            r.success_rate,
            r.mean_length,
            r.memory_goal_share,
            r.memory_size_after
        );
    }
    md.push_str("\nPlots: `success_ema.svg` (online success EMA per run), `memory_growth.svg` (memory entries over memory decisions).\n");
    let markdown = out.join("report.md");
    std::fs::write(&markdown, md).map_err(io)?;

    let to_series = |m: BTreeMap<String, Vec<(f64, f64)>>| {
        m.into_iter().map(|(name, points)| Series { name, points }).collect::<Vec<_>>()
    };
    let success_plot = LinePlot {
        title: format!("Online success (EMA, alpha {SUCCESS_EMA_ALPHA})"),
        x_label: "episode".into(),
        y_label: "success EMA".into(),
        y_range: Some((0.0, 1.0)),
        series: to_series(curves),
    };
    let memory_plot = LinePlot {
        title: "Memory growth".into(),
        x_label: "memory decision".into(),
        y_label: "entries".into(),
        y_range: Some((0.0, (size as f64).max(1.0))),
        series: to_series(growth),
    };
    let mut plots = Vec::new();
    for (name, plot) in [("success_ema.svg", success_plot), ("memory_growth.svg", memory_plot)] {
        let path = out.join(name);
        std::fs::write(&path, plot.to_svg()).map_err(io)?;
        plots.push(path);
    }
    Ok(Report { runs, markdown, plots })
}
