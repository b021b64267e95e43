//! Rows the kernels stream out for `bigrasp-pipeline export` (`Backend::export_trajectories`):
//! a handle that yields one chunk of rows after another, so a writer can turn each
//! into a record batch while the rollout goes on and memory stays flat.

use crate::KernelError;

/// One column of a chunk: `rows` values, or `rows * width` for a list column (row-major).
#[derive(Debug, Clone, PartialEq)]
pub enum ColumnData {
    F32(Vec<f32>),
    I64(Vec<i64>),
    Bool(Vec<bool>),
}

impl ColumnData {
    pub fn len(&self) -> usize {
        match self {
            ColumnData::F32(v) => v.len(),
            ColumnData::I64(v) => v.len(),
            ColumnData::Bool(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn kind(&self) -> &'static str {
        match self {
            ColumnData::F32(_) => "float32",
            ColumnData::I64(_) => "int64",
            ColumnData::Bool(_) => "bool",
        }
    }
}

/// A named column: `width` None for one value per row, Some(w) for w values per row.
#[derive(Debug, Clone, PartialEq)]
pub struct RowColumn {
    pub name: String,
    pub width: Option<usize>,
    pub data: ColumnData,
}

/// A block of rows, every column the same number of rows.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RowChunk {
    pub rows: usize,
    pub columns: Vec<RowColumn>,
}

impl RowChunk {
    pub fn column(&self, name: &str) -> Option<&RowColumn> {
        self.columns.iter().find(|c| c.name == name)
    }
}

/// Chunks of rows from the kernels, pulled one at a time.
pub trait RowStream {
    /// What the kernels report about the rows before the first chunk (a JSON object:
    /// sizes, parameter names, the resolved env and step counts).
    fn info(&self) -> serde_json::Value;
    /// The next chunk; None once every row was returned.
    fn next_chunk(&mut self) -> Result<Option<RowChunk>, KernelError>;
}
