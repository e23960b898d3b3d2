//! Parquet export: a folder per table that DuckDB, pyarrow, Polars and Spark read as is.

use std::path::{Path, PathBuf};

use alldaynav_schemas::TABLE_NAMES;
use futures::TryStreamExt;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;
use serde::Serialize;
use tracing::debug;

use crate::{Lake, LakeError, Result, Snapshot};

/// One exported table.
#[derive(Debug, Clone, Serialize)]
pub struct ExportedTable {
    pub table: String,
    pub version: u64,
    pub rows: u64,
    pub path: PathBuf,
}

impl Lake {
    /// Writes every table at `snapshot` to `out/<table>/part-00000.parquet` (zstd), plus
    /// `out/_snapshot.json` naming the table versions exported.
    pub async fn export_parquet(
        &self,
        out: &Path,
        snapshot: &Snapshot,
    ) -> Result<Vec<ExportedTable>> {
        let io = |path: &Path| {
            let path = path.display().to_string();
            move |source| LakeError::Io { path, source }
        };
        std::fs::create_dir_all(out).map_err(io(out))?;
        let mut exported = Vec::new();
        for table in TABLE_NAMES {
            let version = snapshot.versions.get(*table).copied();
            let ds = self.dataset(table, version).await?;
            let dir = out.join(table);
            std::fs::create_dir_all(&dir).map_err(io(&dir))?;
            let path = dir.join("part-00000.parquet");
            let file = std::fs::File::create(&path).map_err(io(&path))?;
            let schema = std::sync::Arc::new(arrow_schema::Schema::from(ds.schema()));
            let props = WriterProperties::builder()
                .set_compression(Compression::ZSTD(ZstdLevel::default()))
                .build();
            let mut writer = ArrowWriter::try_new(file, schema, Some(props))?;
            let mut stream = ds.scan().try_into_stream().await?;
            let mut rows = 0u64;
            while let Some(batch) = stream.try_next().await? {
                rows += batch.num_rows() as u64;
                writer.write(&batch)?;
            }
            writer.close()?;
            debug!(table, rows, path = %path.display(), "exported");
            exported.push(ExportedTable {
                table: table.to_string(),
                version: ds.version().version,
                rows,
                path,
            });
        }
        let manifest = out.join("_snapshot.json");
        std::fs::write(&manifest, serde_json::to_vec_pretty(snapshot)?).map_err(io(&manifest))?;
        Ok(exported)
    }
}
