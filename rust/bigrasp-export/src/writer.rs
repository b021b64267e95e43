//! One export file, written batch by batch: Arrow IPC (file format) or Parquet.
//!
//! The file is written under a temporary name beside the target (`.NAME.partial`) and
//! renamed into place by `finish`, so `--out` never holds half an export; dropping an
//! unfinished writer removes the temporary file.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use arrow_array::RecordBatch;
use arrow_ipc::writer::FileWriter;
use arrow_schema::SchemaRef;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;

use crate::ExportError;

/// Rows per Parquet row group: bounds what the writer buffers before it writes.
pub const PARQUET_ROW_GROUP: usize = 64 * 1024;

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// Arrow IPC file (`pyarrow.ipc.open_file`, `polars.read_ipc`).
    Arrow,
    /// Parquet, Snappy-compressed (`pyarrow.parquet.read_table`, `polars.read_parquet`).
    Parquet,
}

impl FromStr for Format {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "arrow" => Ok(Format::Arrow),
            "parquet" => Ok(Format::Parquet),
            other => Err(format!("unknown format `{other}`; allowed: arrow, parquet")),
        }
    }
}

enum Inner {
    Arrow(FileWriter<BufWriter<File>>),
    Parquet(ArrowWriter<File>),
}

pub struct ExportWriter {
    inner: Option<Inner>,
    tmp: PathBuf,
    out: PathBuf,
    rows: u64,
    batches: u64,
}

/// What a finished file holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WriteStats {
    pub rows: u64,
    pub batches: u64,
}

fn tmp_path(out: &Path) -> PathBuf {
    let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    out.with_file_name(format!(".{name}.partial"))
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ExportError + '_ {
    move |source| ExportError::Io { path: path.to_path_buf(), source }
}

impl ExportWriter {
    /// Start `out` (which must not exist; its parent directories are created).
    pub fn create(out: &Path, format: Format, schema: SchemaRef) -> Result<Self, ExportError> {
        if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(io(parent))?;
        }
        let tmp = tmp_path(out);
        let file = File::create(&tmp).map_err(io(&tmp))?;
        let inner = match format {
            Format::Arrow => Inner::Arrow(
                FileWriter::try_new(BufWriter::new(file), &schema).map_err(|e| ExportError::arrow(out, e))?,
            ),
            Format::Parquet => {
                let props = WriterProperties::builder()
                    .set_compression(Compression::SNAPPY)
                    .set_max_row_group_size(PARQUET_ROW_GROUP)
                    .build();
                Inner::Parquet(
                    ArrowWriter::try_new(file, schema, Some(props)).map_err(|e| ExportError::parquet(out, e))?,
                )
            }
        };
        Ok(Self { inner: Some(inner), tmp, out: out.to_path_buf(), rows: 0, batches: 0 })
    }

    pub fn write(&mut self, batch: &RecordBatch) -> Result<(), ExportError> {
        match self.inner.as_mut().expect("writer used after finish") {
            Inner::Arrow(w) => w.write(batch).map_err(|e| ExportError::arrow(&self.out, e))?,
            Inner::Parquet(w) => w.write(batch).map_err(|e| ExportError::parquet(&self.out, e))?,
        }
        self.rows += batch.num_rows() as u64;
        self.batches += 1;
        Ok(())
    }

    /// Rows written so far.
    pub fn rows(&self) -> u64 {
        self.rows
    }

    /// Footer, fsync, rename into place.
    pub fn finish(mut self) -> Result<WriteStats, ExportError> {
        let file = match self.inner.take().expect("finish once") {
            Inner::Arrow(mut w) => {
                w.finish().map_err(|e| ExportError::arrow(&self.out, e))?;
                let buf = w.into_inner().map_err(|e| ExportError::arrow(&self.out, e))?;
                buf.into_inner().map_err(|e| ExportError::Io { path: self.tmp.clone(), source: e.into_error() })?
            }
            Inner::Parquet(w) => w.into_inner().map_err(|e| ExportError::parquet(&self.out, e))?,
        };
        file.sync_all().map_err(io(&self.tmp))?;
        std::fs::rename(&self.tmp, &self.out).map_err(io(&self.out))?;
        Ok(WriteStats { rows: self.rows, batches: self.batches })
    }
}

impl Drop for ExportWriter {
    fn drop(&mut self) {
        if self.inner.take().is_some() {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}
