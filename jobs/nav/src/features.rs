//! Frame features in the lake (issue 43): `alldaynav features` computes every frame's frozen
//! features once, with the encoder it is given, and appends them to the `features` table
//! keyed by `obs_id`, with the encoder's name and weights hash in the rows and in lineage.
//! Readers ask for one encoder by hash ([`read_features`]): a frame without features of that
//! encoder is an error naming the table, the encoders found and the command that computes
//! them.

use std::collections::{BTreeMap, BTreeSet};

use alldaynav_lake::{AsOf, Lake, Scan, WriteContext};
use alldaynav_models::nav::NavEncoder;
use alldaynav_models::nav::features::{dequantise, quantise};
use alldaynav_schemas::{FeatureRow, ObservationRow};
use serde::{Deserialize, Serialize};
use tracing::info;

use crate::NavError;

/// Settings of a feature job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FeatureJobConfig {
    /// Only this run's frames (all runs when `None`).
    pub run_id: Option<String>,
    /// Frames encoded per batch.
    pub batch: usize,
}

impl Default for FeatureJobConfig {
    fn default() -> Self {
        Self { run_id: None, batch: 64 }
    }
}

/// What a feature job did.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct FeatureJobSummary {
    pub frames: u64,
    /// Frames that already had features of this encoder (left as they are).
    pub already_computed: u64,
    pub computed: u64,
    pub seconds: f64,
}

/// The `obs_id`s that have features of `encoder_hash`.
async fn computed_ids(lake: &Lake, encoder_hash: &str) -> Result<BTreeSet<String>, NavError> {
    let scan = Scan::default()
        .filter(format!("encoder_hash = {}", alldaynav_lake::sql_string(encoder_hash)))
        .columns(&["obs_id"]);
    let mut out = BTreeSet::new();
    for b in lake.scan("features", None, &scan).await? {
        let col = b.column(0).as_any().downcast_ref::<arrow_array::StringArray>();
        if let Some(col) = col {
            out.extend(col.iter().flatten().map(str::to_string));
        }
    }
    Ok(out)
}

/// Computes the features of every frame of the snapshot `as_of` (of one run with
/// `cfg.run_id`) that has none of this encoder yet, and appends them (one commit per batch,
/// so an interrupted job keeps what it wrote and a rerun goes on from there).
pub async fn compute_features(
    lake: &Lake,
    encoder: &NavEncoder,
    as_of: &AsOf,
    cfg: &FeatureJobConfig,
) -> Result<FeatureJobSummary, NavError> {
    let t0 = std::time::Instant::now();
    let snapshot = lake.resolve(as_of).await?;
    let version = snapshot.versions.get("observations").copied();
    let mut scan = Scan::default();
    if let Some(run) = &cfg.run_id {
        scan = scan.filter(format!("run_id = {}", alldaynav_lake::sql_string(run)));
    }
    let frames: Vec<ObservationRow> = lake.read(version, &scan).await?;
    let done = computed_ids(lake, encoder.hash()).await?;
    let todo: Vec<&ObservationRow> = frames.iter().filter(|o| !done.contains(&o.obs_id)).collect();
    let mut summary = FeatureJobSummary {
        frames: frames.len() as u64,
        already_computed: (frames.len() - todo.len()) as u64,
        ..Default::default()
    };
    info!(
        frames = summary.frames,
        to_compute = todo.len(),
        encoder = encoder.name(),
        hash = encoder.hash(),
        "features"
    );
    let ctx = WriteContext::new("features", "features")
        .reading(&snapshot, &["observations"])
        .with_params(&serde_json::json!({
            "encoder": encoder.name(),
            "encoder_hash": encoder.hash(),
            "encoder_dir": encoder.dir().display().to_string(),
            "run_id": cfg.run_id,
        }));
    let bar = alldaynav_lake::progress::bar(todo.len() as u64, "features (frames)");
    for chunk in todo.chunks(cfg.batch.max(1)) {
        let images = chunk
            .iter()
            .map(|o| {
                image::load_from_memory(&o.image).map(|i| i.to_rgb8()).map_err(|e| {
                    NavError::Config(format!(
                        "observations row {}: its {} image does not decode ({e})",
                        o.obs_id, o.image_format
                    ))
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let refs: Vec<&image::RgbImage> = images.iter().collect();
        let feats = encoder.encode(&refs)?;
        let rows: Vec<FeatureRow> = chunk
            .iter()
            .zip(&feats)
            .map(|(o, f)| FeatureRow {
                obs_id: o.obs_id.clone(),
                run_id: o.run_id.clone(),
                encoder: encoder.name().to_string(),
                encoder_hash: encoder.hash().to_string(),
                cells: encoder.cells() as i32,
                cell_dim: encoder.cell_dim() as i32,
                features: quantise(&f.cells),
            })
            .collect();
        lake.append(&rows, &ctx).await?;
        summary.computed += rows.len() as u64;
        bar.inc(rows.len() as u64);
    }
    bar.finish_and_clear();
    summary.seconds = t0.elapsed().as_secs_f64();
    Ok(summary)
}

/// The features of `obs_ids` made by `encoder` (in the order asked), dequantised. A frame
/// without them is an error that names the frame, the encoders its rows were made by, and
/// the command that computes them.
pub async fn read_features(
    lake: &Lake,
    encoder: &NavEncoder,
    obs_ids: &[String],
) -> Result<Vec<Vec<f32>>, NavError> {
    let mut found: BTreeMap<String, Vec<f32>> = BTreeMap::new();
    let mut others: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for chunk in obs_ids.chunks(500) {
        let list = alldaynav_lake::sql_strings(chunk);
        let rows: Vec<FeatureRow> =
            lake.read(None, &Scan::default().filter(format!("obs_id IN ({list})"))).await?;
        for r in rows {
            if r.encoder_hash == encoder.hash() {
                found.insert(r.obs_id, dequantise(&r.features));
            } else {
                others
                    .entry(r.obs_id)
                    .or_default()
                    .insert(format!("{} ({})", r.encoder, r.encoder_hash));
            }
        }
    }
    obs_ids
        .iter()
        .map(|id| {
            found.get(id).cloned().ok_or_else(|| {
                let seen = others
                    .get(id)
                    .map(|s| s.iter().cloned().collect::<Vec<_>>().join(", "))
                    .unwrap_or_else(|| "none".into());
                NavError::Config(format!(
                    "frame {id} of table observations has no features of encoder {} ({}) in \
                     table features (encoders found for it: {seen}); compute them with \
                     `alldaynav features --encoder {}`",
                    encoder.name(),
                    encoder.hash(),
                    encoder.dir().display()
                ))
            })
        })
        .collect()
}
