//! SQL over the lake: a DataFusion session with every table registered through lance's
//! DataFusion table provider, vector UDFs, and the named queries of `queries/sql/`.

mod named;
mod output;
pub mod plot;
pub mod report;
mod udf;

use std::collections::BTreeMap;
use std::sync::Arc;

use alldaynav_lake::{AsOf, Lake, LakeError, Snapshot};
use alldaynav_schemas::TABLE_NAMES;
use arrow_array::RecordBatch;
use arrow_schema::SchemaRef;
use datafusion::catalog::{SchemaProvider, TableProvider};
use datafusion::error::DataFusionError;
use datafusion::prelude::{SessionConfig, SessionContext};
use lance::datafusion::LanceTableProvider;

pub use named::{NamedQuery, named_queries, named_query};
pub use output::{OutputFormat, format_batches, write_batches};
pub use report::{Report, RunFigures, write_report};
pub use udf::{cosine_distance_udf, cosine_similarity_udf};

/// What SQL over the lake can fail with.
#[derive(Debug, thiserror::Error)]
pub enum QueryError {
    #[error(transparent)]
    Lake(#[from] LakeError),
    #[error("SQL error: {}", first_line(.0))]
    Sql(String),
    #[error(
        "unknown named query `{name}` (known: {known}); list them with `alldaynav query --list`"
    )]
    UnknownQuery { name: String, known: String },
    #[error("named query `{query}` has no parameter `{param}` (it takes: {known})")]
    UnknownParam { query: String, param: String, known: String },
    #[error("output error: {0}")]
    Output(String),
}

impl From<DataFusionError> for QueryError {
    fn from(e: DataFusionError) -> Self {
        // Plan errors carry the useful part ("table 'x' not found") after a prefix.
        let text = e.to_string();
        match LakeError::missing_data_file(&text) {
            Some(damage) => QueryError::Lake(damage),
            None => QueryError::Sql(text),
        }
    }
}

impl From<QueryError> for DataFusionError {
    fn from(e: QueryError) -> Self {
        DataFusionError::External(Box::new(e))
    }
}

fn first_line(s: &str) -> String {
    s.lines().next().unwrap_or(s).to_string()
}

/// A DataFusion session over one snapshot of a lake.
#[derive(Clone)]
pub struct LakeSql {
    ctx: SessionContext,
    snapshot: Snapshot,
}

impl std::fmt::Debug for LakeSql {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LakeSql").field("snapshot", &self.snapshot).finish()
    }
}

/// The lake's tables as a DataFusion schema, kept in a `BTreeMap` so that
/// `information_schema` lists them in name order (DataFusion's default schema is a hash map,
/// whose order would leak into results).
#[derive(Debug)]
struct LakeSchema {
    tables: BTreeMap<String, Arc<dyn TableProvider>>,
}

#[async_trait::async_trait]
impl SchemaProvider for LakeSchema {
    fn table_names(&self) -> Vec<String> {
        self.tables.keys().cloned().collect()
    }

    async fn table(&self, name: &str) -> Result<Option<Arc<dyn TableProvider>>, DataFusionError> {
        Ok(self.tables.get(name).cloned())
    }

    fn table_exist(&self, name: &str) -> bool {
        self.tables.contains_key(name)
    }
}

/// The result of a query: the schema (known even for zero rows) and the batches.
#[derive(Debug, Clone)]
pub struct QueryResult {
    pub schema: SchemaRef,
    pub batches: Vec<RecordBatch>,
}

impl QueryResult {
    pub fn num_rows(&self) -> usize {
        self.batches.iter().map(RecordBatch::num_rows).sum()
    }
}

impl LakeSql {
    /// Registers every table of `lake` as it was at `as_of`.
    pub async fn new(lake: &Lake, as_of: &AsOf) -> Result<Self, QueryError> {
        let snapshot = lake.resolve(as_of).await?;
        // information_schema lets users list tables and columns in SQL.
        let config = SessionConfig::new().with_information_schema(true).with_target_partitions(2);
        let ctx = SessionContext::new_with_config(config);
        let mut tables: BTreeMap<String, Arc<dyn TableProvider>> = BTreeMap::new();
        for table in TABLE_NAMES {
            let version = snapshot.versions.get(*table).copied();
            let ds = lake.dataset(table, version).await?;
            tables.insert(table.to_string(), Arc::new(LanceTableProvider::new(ds, false, false)));
        }
        let catalog = ctx
            .catalog("datafusion")
            .ok_or_else(|| QueryError::Sql("DataFusion's default catalog is missing".into()))?;
        catalog.register_schema("public", Arc::new(LakeSchema { tables }))?;
        ctx.register_udf(cosine_distance_udf());
        ctx.register_udf(cosine_similarity_udf());
        Ok(Self { ctx, snapshot })
    }

    /// The table versions this session reads.
    pub fn snapshot(&self) -> &Snapshot {
        &self.snapshot
    }

    /// The underlying DataFusion session.
    pub fn context(&self) -> &SessionContext {
        &self.ctx
    }

    /// Runs one SQL statement. The session is read-only: statements that would change the
    /// lake are rejected (all writes go through the lake API and its lineage).
    pub async fn sql(&self, sql: &str) -> Result<QueryResult, QueryError> {
        let options = datafusion::execution::context::SQLOptions::new()
            .with_allow_ddl(false)
            .with_allow_dml(false);
        let df = self.ctx.sql_with_options(sql, options).await?;
        let schema: SchemaRef = Arc::new(df.schema().as_arrow().clone());
        let batches = df.collect().await?;
        Ok(QueryResult { schema, batches })
    }

    /// Runs a named query from `queries/sql/` with its parameters' defaults.
    pub async fn named(&self, name: &str) -> Result<QueryResult, QueryError> {
        self.named_with(name, &[]).await
    }

    /// Runs a named query with `name=value` parameters (bound as SQL string literals).
    pub async fn named_with(
        &self,
        name: &str,
        params: &[(String, String)],
    ) -> Result<QueryResult, QueryError> {
        let q = named_query(name)?;
        self.sql(&q.bind(params)?).await
    }
}
