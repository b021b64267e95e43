//! Run directories and the Arrow IPC tables inside them.
//!
//! A table is written one record batch per row (one iteration, one evaluation)
//! and flushed after each, so a reader sees every finished iteration even while
//! the run goes on. A file whose writer died before its footer is still read
//! back (as the IPC stream it contains).

use std::fs::{self, File};
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{Array, ArrayRef, BinaryArray, BooleanArray, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow_ipc::reader::{FileReader, StreamReader};
use arrow_ipc::writer::{FileWriter, IpcWriteOptions};
use arrow_ipc::MetadataVersion;
use arrow_schema::{ArrowError, DataType, Field, Schema, SchemaRef};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: Arrow error: {source}")]
    Arrow {
        path: PathBuf,
        #[source]
        source: ArrowError,
    },
    #[error("{path}: row does not match the table's schema: {message}")]
    Schema { path: PathBuf, message: String },
    #[error("{path}: {message}")]
    RunDir { path: PathBuf, message: String },
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> StoreError + '_ {
    move |source| StoreError::Io { path: path.to_path_buf(), source }
}

fn arrow_err(path: &Path) -> impl FnOnce(ArrowError) -> StoreError + '_ {
    move |source| StoreError::Arrow { path: path.to_path_buf(), source }
}

/// One cell of a table row.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    F64(f64),
    I64(i64),
    Bool(bool),
    Str(String),
    /// Raw bytes (e.g. PNG images), an Arrow `Binary` column.
    Bytes(Vec<u8>),
}

impl Value {
    fn data_type(&self) -> DataType {
        match self {
            Value::F64(_) => DataType::Float64,
            Value::I64(_) => DataType::Int64,
            Value::Bool(_) => DataType::Boolean,
            Value::Str(_) => DataType::Utf8,
            Value::Bytes(_) => DataType::Binary,
        }
    }

    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::F64(v) => Some(*v),
            Value::I64(v) => Some(*v as f64),
            Value::Bool(v) => Some(f64::from(u8::from(*v))),
            Value::Str(_) | Value::Bytes(_) => None,
        }
    }

    pub fn to_json(&self) -> serde_json::Value {
        match self {
            Value::F64(v) => {
                serde_json::Number::from_f64(*v).map_or(serde_json::Value::Null, serde_json::Value::Number)
            }
            Value::I64(v) => serde_json::Value::from(*v),
            Value::Bool(v) => serde_json::Value::from(*v),
            Value::Str(v) => serde_json::Value::from(v.as_str()),
            Value::Bytes(v) => serde_json::Value::from(format!("<{} bytes>", v.len())),
        }
    }
}

/// An ordered row: column name and value.
pub type Row = Vec<(String, Value)>;

/// Append-only Arrow IPC file whose schema comes with its first row (float columns may
/// be added later: `append_rows`).
pub struct TableWriter {
    path: PathBuf,
    writer: Option<FileWriter<BufWriter<File>>>,
    schema: Option<SchemaRef>,
}

impl TableWriter {
    /// Create (truncate) the file; the schema comes with the first row.
    pub fn create(path: impl Into<PathBuf>) -> Self {
        Self { path: path.into(), writer: None, schema: None }
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn append(&mut self, row: &Row) -> Result<(), StoreError> {
        self.append_rows(std::slice::from_ref(row))
    }

    /// Append rows as one record batch, flushed. Columns are matched by name. A float
    /// column the table lacks is added (the file is rewritten, earlier rows NaN there),
    /// and a float column a row lacks is NaN in it: a run resumed by kernels that report
    /// one metric more or less goes on in the same table. Any other difference (a type,
    /// a missing non-float column) is an error.
    pub fn append_rows(&mut self, rows: &[Row]) -> Result<(), StoreError> {
        let Some(first) = rows.first() else { return Ok(()) };
        let schema = match self.schema.clone() {
            Some(schema) => schema,
            None => {
                let schema = schema_of(first);
                self.writer = Some(file_writer(&self.path, &schema)?);
                self.schema = Some(schema.clone());
                schema
            }
        };
        let mut added: Vec<Field> = Vec::new();
        for (name, value) in rows.iter().flatten() {
            if schema.index_of(name).is_err() && !added.iter().any(|f| f.name() == name) {
                if value.data_type() != DataType::Float64 {
                    return Err(self.schema_error(format!(
                        "column `{name}` ({}) is not in the table, and only float columns can be added",
                        value.data_type()
                    )));
                }
                added.push(Field::new(name, DataType::Float64, false));
            }
        }
        let schema = if added.is_empty() { schema } else { self.add_float_columns(added)? };
        let batch = self.batch(&schema, rows)?;
        let writer = self.writer.as_mut().expect("writer set with schema");
        writer.write(&batch).map_err(arrow_err(&self.path))?;
        writer.flush().map_err(arrow_err(&self.path))?;
        Ok(())
    }

    fn schema_error(&self, message: String) -> StoreError {
        StoreError::Schema { path: self.path.clone(), message }
    }

    /// `rows` as one batch of `schema`, by column name; a float column a row lacks is NaN.
    fn batch(&self, schema: &SchemaRef, rows: &[Row]) -> Result<RecordBatch, StoreError> {
        let mut cells: Vec<Vec<&Value>> = vec![Vec::with_capacity(rows.len()); schema.fields().len()];
        for row in rows {
            let mut seen = vec![false; cells.len()];
            for (name, value) in row {
                let j = schema.index_of(name).expect("columns added before");
                let field = &schema.fields()[j];
                if field.data_type() != &value.data_type() {
                    return Err(self.schema_error(format!(
                        "column `{name}` ({}) where `{}` ({}) was expected",
                        value.data_type(),
                        field.name(),
                        field.data_type()
                    )));
                }
                cells[j].push(value);
                seen[j] = true;
            }
            for (j, field) in schema.fields().iter().enumerate().filter(|(j, _)| !seen[*j]) {
                if field.data_type() != &DataType::Float64 {
                    return Err(self.schema_error(format!(
                        "column `{}` ({}) is missing",
                        field.name(),
                        field.data_type()
                    )));
                }
                cells[j].push(&Value::F64(f64::NAN));
            }
        }
        let columns: Vec<ArrayRef> = schema
            .fields()
            .iter()
            .zip(cells)
            .map(|(field, cells)| -> ArrayRef {
                let cells = cells.into_iter();
                match field.data_type() {
                    DataType::Float64 => Arc::new(
                        cells
                            .map(|v| if let Value::F64(x) = v { *x } else { unreachable!("checked") })
                            .collect::<Float64Array>(),
                    ),
                    DataType::Int64 => Arc::new(
                        cells
                            .map(|v| if let Value::I64(x) = v { *x } else { unreachable!("checked") })
                            .collect::<Int64Array>(),
                    ),
                    DataType::Boolean => {
                        Arc::new(cells.map(|v| Some(matches!(v, Value::Bool(true)))).collect::<BooleanArray>())
                    }
                    DataType::Utf8 => Arc::new(
                        cells
                            .map(|v| if let Value::Str(x) = v { Some(x.as_str()) } else { unreachable!("checked") })
                            .collect::<StringArray>(),
                    ),
                    _ => Arc::new(
                        cells
                            .map(|v| if let Value::Bytes(x) = v { Some(x.as_slice()) } else { unreachable!("checked") })
                            .collect::<BinaryArray>(),
                    ),
                }
            })
            .collect();
        RecordBatch::try_new(schema.clone(), columns).map_err(arrow_err(&self.path))
    }

    /// Widen the table by float columns: the rows so far are rewritten with NaN in them,
    /// and appends go on into the rewritten file.
    fn add_float_columns(&mut self, added: Vec<Field>) -> Result<SchemaRef, StoreError> {
        self.finish()?;
        let rows = read_table(&self.path)?;
        let old = self.schema.take().expect("a table with rows has a schema");
        let schema =
            Arc::new(Schema::new(old.fields().iter().map(|f| f.as_ref().clone()).chain(added).collect::<Vec<_>>()));
        self.rewrite(schema.clone(), &rows)?;
        Ok(schema)
    }

    /// Replace the file by `rows` under `schema` (temporary file, fsync, rename: a crash
    /// leaves the old table or the new one) and go on appending into it.
    fn rewrite(&mut self, schema: SchemaRef, rows: &[Row]) -> Result<(), StoreError> {
        let name = self.path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let tmp = self.path.with_file_name(format!(".{name}.rewrite"));
        let mut writer = file_writer(&tmp, &schema)?;
        if !rows.is_empty() {
            writer.write(&self.batch(&schema, rows)?).map_err(arrow_err(&tmp))?;
        }
        writer.flush().map_err(arrow_err(&tmp))?;
        writer.get_mut().get_ref().sync_all().map_err(io_err(&tmp))?;
        fs::rename(&tmp, &self.path).map_err(io_err(&self.path))?;
        self.writer = Some(writer);
        self.schema = Some(schema);
        Ok(())
    }

    /// Reopen a table to go on appending after a resume: the rows `keep` accepts are
    /// rewritten (a missing file is an empty table) and the others returned. Later
    /// appends follow the kept rows.
    pub fn reopen(path: impl Into<PathBuf>, keep: impl Fn(&Row) -> bool) -> Result<(Self, Vec<Row>), StoreError> {
        let path = path.into();
        let rows = if path.exists() { read_table(&path)? } else { Vec::new() };
        let (kept, dropped): (Vec<Row>, Vec<Row>) = rows.into_iter().partition(|r| keep(r));
        let mut writer = Self::create(&path);
        match kept.first() {
            Some(first) => writer.rewrite(schema_of(first), &kept)?,
            None if path.exists() => fs::remove_file(&path).map_err(io_err(&path))?,
            None => {}
        }
        Ok((writer, dropped))
    }

    /// Write the footer and sync. Dropping without `finish` leaves a footer-less file
    /// that `read_table` still reads.
    pub fn finish(&mut self) -> Result<(), StoreError> {
        if let Some(mut writer) = self.writer.take() {
            writer.finish().map_err(arrow_err(&self.path))?;
            let file = writer.into_inner().map_err(arrow_err(&self.path))?;
            let file =
                file.into_inner().map_err(|e| StoreError::Io { path: self.path.clone(), source: e.into_error() })?;
            file.sync_all().map_err(io_err(&self.path))?;
        }
        Ok(())
    }
}

impl Drop for TableWriter {
    fn drop(&mut self) {
        let _ = self.finish();
    }
}

/// A new IPC file at `path`. Buffers are 8-byte aligned (the format's minimum) rather
/// than arrow-rs's default 64: a table is appended one small batch per row, and 64-byte
/// padding of each column's buffers made most of the file zeros.
fn file_writer(path: &Path, schema: &Schema) -> Result<FileWriter<BufWriter<File>>, StoreError> {
    let file = File::create(path).map_err(io_err(path))?;
    let options = IpcWriteOptions::try_new(8, false, MetadataVersion::V5).map_err(arrow_err(path))?;
    FileWriter::try_new_with_options(BufWriter::new(file), schema, options).map_err(arrow_err(path))
}

/// The schema a table takes from its first row: the row's columns in order, not null.
fn schema_of(row: &Row) -> SchemaRef {
    Arc::new(Schema::new(row.iter().map(|(name, v)| Field::new(name, v.data_type(), false)).collect::<Vec<_>>()))
}

/// Whether a train metrics row measures episodes, from its `episodes_done` column: a
/// rollout in which no episode ended reports success and return 0, not a measurement.
/// Rows without the column (older or other tables) count as measured.
pub fn episode_ended(episodes_done: Option<f64>) -> bool {
    episodes_done.is_none_or(|n| n > 0.0)
}

/// Read every row of an Arrow IPC file written by `TableWriter`.
pub fn read_table(path: &Path) -> Result<Vec<Row>, StoreError> {
    let batches = read_batches(path)?;
    let mut rows = Vec::new();
    for batch in batches {
        let schema = batch.schema();
        for i in 0..batch.num_rows() {
            let mut row = Row::new();
            for (field, column) in schema.fields().iter().zip(batch.columns()) {
                row.push((field.name().clone(), cell(column.as_ref(), i, path)?));
            }
            rows.push(row);
        }
    }
    Ok(rows)
}

fn read_batches(path: &Path) -> Result<Vec<RecordBatch>, StoreError> {
    let mut file = File::open(path).map_err(io_err(path))?;
    match FileReader::try_new(&mut file, None) {
        Ok(reader) => reader.collect::<Result<Vec<_>, _>>().map_err(arrow_err(path)),
        Err(_) => {
            // No footer (writer killed): after the magic and its padding (up to the
            // writer's alignment) the body is an IPC stream, starting with 0xFFFFFFFF.
            file.seek(SeekFrom::Start(0)).map_err(io_err(path))?;
            let mut bytes = Vec::new();
            file.read_to_end(&mut bytes).map_err(io_err(path))?;
            if !bytes.starts_with(b"ARROW1") {
                return Err(StoreError::RunDir { path: path.to_path_buf(), message: "not an Arrow IPC file".into() });
            }
            let start = (8..bytes.len().min(128)).step_by(8).find(|&i| bytes[i..].starts_with(&[0xFF; 4]));
            let Some(start) = start else {
                return Ok(Vec::new());
            };
            let mut file = std::io::Cursor::new(&bytes[start..]);
            let reader = StreamReader::try_new(&mut file, None).map_err(arrow_err(path))?;
            // Keep the complete batches; a torn last message ends the table.
            Ok(reader.take_while(Result::is_ok).map(Result::unwrap).collect())
        }
    }
}

fn cell(column: &dyn Array, i: usize, path: &Path) -> Result<Value, StoreError> {
    let any = column.as_any();
    if let Some(a) = any.downcast_ref::<Float64Array>() {
        Ok(Value::F64(a.value(i)))
    } else if let Some(a) = any.downcast_ref::<Int64Array>() {
        Ok(Value::I64(a.value(i)))
    } else if let Some(a) = any.downcast_ref::<BooleanArray>() {
        Ok(Value::Bool(a.value(i)))
    } else if let Some(a) = any.downcast_ref::<StringArray>() {
        Ok(Value::Str(a.value(i).to_string()))
    } else if let Some(a) = any.downcast_ref::<BinaryArray>() {
        Ok(Value::Bytes(a.value(i).to_vec()))
    } else {
        Err(StoreError::Schema {
            path: path.to_path_buf(),
            message: format!("unsupported column type {}", column.data_type()),
        })
    }
}

/// Write `bytes` to `path` atomically: temporary file, fsync, rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), StoreError> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp"));
    let mut f = File::create(&tmp).map_err(io_err(&tmp))?;
    f.write_all(bytes).map_err(io_err(&tmp))?;
    f.sync_all().map_err(io_err(&tmp))?;
    fs::rename(&tmp, path).map_err(io_err(path))?;
    Ok(())
}

/// The layout of a run directory.
#[derive(Debug, Clone)]
pub struct RunDir {
    pub root: PathBuf,
}

impl RunDir {
    pub const CONFIG: &'static str = "config.toml";
    pub const METRICS: &'static str = "metrics.arrow";
    pub const EVAL: &'static str = "eval.arrow";
    pub const SUMMARY: &'static str = "summary.json";
    pub const LOG: &'static str = "run.log";
    pub const CHECKPOINTS: &'static str = "checkpoints";

    /// Create a new run directory; refuses an existing non-empty one.
    pub fn create(root: &Path) -> Result<Self, StoreError> {
        if root.exists() && fs::read_dir(root).map_err(io_err(root))?.next().is_some() {
            return Err(StoreError::RunDir {
                path: root.to_path_buf(),
                message: "already exists and is not empty; pick another --out".into(),
            });
        }
        fs::create_dir_all(root.join(Self::CHECKPOINTS)).map_err(io_err(root))?;
        Ok(Self { root: root.to_path_buf() })
    }

    /// Open an existing run directory (it must hold a resolved config).
    pub fn open(root: &Path) -> Result<Self, StoreError> {
        if !root.is_dir() {
            return Err(StoreError::RunDir { path: root.to_path_buf(), message: "no such run directory".into() });
        }
        if !root.join(Self::CONFIG).is_file() {
            return Err(StoreError::RunDir {
                path: root.to_path_buf(),
                message: format!("not a run directory: no {}", Self::CONFIG),
            });
        }
        Ok(Self { root: root.to_path_buf() })
    }

    pub fn config(&self) -> PathBuf {
        self.root.join(Self::CONFIG)
    }
    pub fn metrics(&self) -> PathBuf {
        self.root.join(Self::METRICS)
    }
    pub fn eval(&self) -> PathBuf {
        self.root.join(Self::EVAL)
    }
    pub fn summary(&self) -> PathBuf {
        self.root.join(Self::SUMMARY)
    }
    pub fn log(&self) -> PathBuf {
        self.root.join(Self::LOG)
    }
    pub fn checkpoints(&self) -> PathBuf {
        self.root.join(Self::CHECKPOINTS)
    }
    pub fn checkpoint(&self, name: &str) -> PathBuf {
        self.checkpoints().join(name)
    }

    /// Names of the complete checkpoints (those with a manifest), oldest first.
    pub fn list_checkpoints(&self) -> Result<Vec<String>, StoreError> {
        let dir = self.checkpoints();
        if !dir.is_dir() {
            return Ok(Vec::new());
        }
        let mut names: Vec<String> = fs::read_dir(&dir)
            .map_err(io_err(&dir))?
            .filter_map(Result::ok)
            .filter(|e| e.path().join(CHECKPOINT_MANIFEST).is_file())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| !n.starts_with('.'))
            .collect();
        names.sort();
        Ok(names)
    }
}

/// Written last into a checkpoint directory: its presence marks it complete.
pub const CHECKPOINT_MANIFEST: &str = "manifest.json";
/// A checkpoint's whole training state (written by the kernels).
pub const CHECKPOINT_STATE: &str = "state.npz";
/// The same without env states and replay buffer (a few MB; written beside it).
pub const PORTABLE_CHECKPOINT_STATE: &str = "portable.npz";

/// Whether checkpoint `dir` holds only the portable state, as after a run directory was
/// copied without its `state.npz` files: resuming from it starts the envs afresh.
pub fn is_portable_only(dir: &Path) -> bool {
    !dir.join(CHECKPOINT_STATE).is_file() && dir.join(PORTABLE_CHECKPOINT_STATE).is_file()
}

/// Save a checkpoint directory atomically: `fill` writes into a temporary
/// directory, the manifest goes in last, then one rename publishes it
/// (replacing an older checkpoint of the same name).
pub fn publish_checkpoint(
    target: &Path,
    manifest: &serde_json::Value,
    fill: impl FnOnce(&Path) -> Result<(), String>,
) -> Result<(), StoreError> {
    publish_checkpoint_with(target, manifest, false, fill)
}

/// The hidden sibling where [`publish_checkpoint_with`] keeps a checkpoint's previous
/// version: what a resume falls back to when the newest one is damaged.
pub fn previous_checkpoint(target: &Path) -> PathBuf {
    let name = target.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    target.with_file_name(format!(".{name}.prev"))
}

/// [`publish_checkpoint`]; with `keep_previous` the replaced version moves to
/// [`previous_checkpoint`] instead of being deleted.
pub fn publish_checkpoint_with(
    target: &Path,
    manifest: &serde_json::Value,
    keep_previous: bool,
    fill: impl FnOnce(&Path) -> Result<(), String>,
) -> Result<(), StoreError> {
    let parent = target.parent().unwrap_or(Path::new("."));
    let name = target.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = parent.join(format!(".{name}.partial"));
    if tmp.exists() {
        fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
    }
    fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
    let filled = fill(&tmp).map_err(|message| StoreError::RunDir { path: tmp.clone(), message }).and_then(|()| {
        let bytes = serde_json::to_vec_pretty(manifest).expect("json value serialises");
        write_atomic(&tmp.join(CHECKPOINT_MANIFEST), &bytes)
    });
    if let Err(e) = filled {
        // A full disk, say: give back the space; the published checkpoint is untouched.
        let _ = fs::remove_dir_all(&tmp);
        return Err(e);
    }
    if target.exists() && keep_previous {
        let prev = previous_checkpoint(target);
        if prev.exists() {
            fs::remove_dir_all(&prev).map_err(io_err(&prev))?;
        }
        fs::rename(target, &prev).map_err(io_err(target))?;
        fs::rename(&tmp, target).map_err(io_err(target))?;
    } else if target.exists() {
        let old = parent.join(format!(".{name}.old"));
        if old.exists() {
            fs::remove_dir_all(&old).map_err(io_err(&old))?;
        }
        fs::rename(target, &old).map_err(io_err(target))?;
        fs::rename(&tmp, target).map_err(io_err(target))?;
        fs::remove_dir_all(&old).map_err(io_err(&old))?;
    } else {
        fs::rename(&tmp, target).map_err(io_err(target))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(i: i64, x: f64) -> Row {
        vec![
            ("iteration".into(), Value::I64(i)),
            ("loss".into(), Value::F64(x)),
            ("ok".into(), Value::Bool(i % 2 == 0)),
            ("phase".into(), Value::Str("ppo".into())),
        ]
    }

    #[test]
    fn rows_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.arrow");
        let mut w = TableWriter::create(&path);
        for i in 0..5 {
            w.append(&row(i, i as f64 * 0.5)).unwrap();
        }
        w.finish().unwrap();
        let rows = read_table(&path).unwrap();
        assert_eq!(rows.len(), 5);
        assert_eq!(rows[3], row(3, 1.5));
    }

    #[test]
    fn footerless_file_is_still_readable() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.arrow");
        let mut w = TableWriter::create(&path);
        for i in 0..3 {
            w.append(&row(i, 1.0)).unwrap();
        }
        std::mem::forget(w); // as if the process was killed: no footer
        let rows = read_table(&path).unwrap();
        assert_eq!(rows.len(), 3);
    }

    #[test]
    fn reopen_keeps_accepted_rows_and_appends_after_them() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.arrow");
        let mut w = TableWriter::create(&path);
        for i in 0..6 {
            w.append(&row(i, i as f64)).unwrap();
        }
        std::mem::forget(w); // killed: no footer
        let keep = |r: &Row| matches!(r[0].1, Value::I64(i) if i < 4);
        let (mut w, dropped) = TableWriter::reopen(&path, keep).unwrap();
        assert_eq!(dropped, vec![row(4, 4.0), row(5, 5.0)]);
        assert_eq!(read_table(&path).unwrap().len(), 4, "kept rows are on disk before any append");
        w.append(&row(4, 40.0)).unwrap();
        w.finish().unwrap();
        let rows = read_table(&path).unwrap();
        assert_eq!(rows.len(), 5);
        assert_eq!(rows[3], row(3, 3.0));
        assert_eq!(rows[4], row(4, 40.0));
        // A table that never existed reopens empty; nothing kept leaves no file behind.
        let (_, none) = TableWriter::reopen(dir.path().join("new.arrow"), |_| true).unwrap();
        assert!(none.is_empty() && !dir.path().join("new.arrow").exists());
    }

    #[test]
    fn schema_mismatch_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = TableWriter::create(dir.path().join("m.arrow"));
        w.append(&row(0, 1.0)).unwrap();
        let mut bad = row(1, 1.0);
        bad[1].1 = Value::I64(3);
        let err = w.append(&bad).unwrap_err().to_string();
        assert!(err.contains("`loss`"), "{err}");
        // Only float columns come and go.
        let mut extra = row(1, 1.0);
        extra.push(("count".into(), Value::I64(3)));
        let err = w.append(&extra).unwrap_err().to_string();
        assert!(err.contains("`count`") && err.contains("only float columns"), "{err}");
        let mut missing = row(1, 1.0);
        missing.remove(3);
        let err = w.append(&missing).unwrap_err().to_string();
        assert!(err.contains("`phase`") && err.contains("missing"), "{err}");
        // The table is unchanged by the refused rows.
        drop(w);
        assert_eq!(read_table(&dir.path().join("m.arrow")).unwrap(), vec![row(0, 1.0)]);
    }

    #[test]
    fn a_row_per_batch_costs_little_more_than_its_metadata() {
        // A metrics table: one batch per iteration, 33 columns (264 bytes of data a row).
        // With arrow-rs's default 64-byte alignment a row took about 6 KB.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.arrow");
        let mut w = TableWriter::create(&path);
        for i in 0..100 {
            let mut r: Row = vec![("iteration".into(), Value::I64(i))];
            r.extend((0..32).map(|j| (format!("metric_{j}"), Value::F64(f64::from(j)))));
            w.append(&r).unwrap();
        }
        drop(w);
        let per_row = fs::metadata(&path).unwrap().len() / 100;
        assert!(per_row < 2500, "{per_row} bytes a row");
        assert_eq!(read_table(&path).unwrap().len(), 100);
    }

    #[test]
    fn a_resumed_table_takes_a_new_float_column_and_pads_a_missing_one() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.arrow");
        let mut w = TableWriter::create(&path);
        w.append_rows(&[row(1, 1.0), row(2, 2.0), row(3, 3.0)]).unwrap();
        drop(w);
        // A resume from iteration 2 by kernels that report one metric more.
        let (mut w, dropped) =
            TableWriter::reopen(&path, |r| r[0].1 == Value::I64(1) || r[0].1 == Value::I64(2)).unwrap();
        assert_eq!(dropped.len(), 1);
        let mut wider = row(3, 30.0);
        wider.push(("gripper_std".into(), Value::F64(0.5)));
        w.append(&wider).unwrap();
        // And a row without `loss` (a metric gone): NaN there, the table stays readable.
        let mut narrower = row(4, 0.0);
        narrower.remove(1);
        narrower.push(("gripper_std".into(), Value::F64(0.25)));
        w.append(&narrower).unwrap();
        drop(w);
        let rows = read_table(&path).unwrap();
        assert_eq!(rows.len(), 4);
        let col = |r: &Row, name: &str| r.iter().find(|(n, _)| n == name).map(|(_, v)| v.clone()).unwrap();
        let names: Vec<&str> = rows[0].iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(names, ["iteration", "loss", "ok", "phase", "gripper_std"]);
        assert!(matches!(col(&rows[0], "gripper_std"), Value::F64(x) if x.is_nan()));
        assert_eq!(col(&rows[1], "loss"), Value::F64(2.0));
        assert_eq!(col(&rows[2], "gripper_std"), Value::F64(0.5));
        assert!(matches!(col(&rows[3], "loss"), Value::F64(x) if x.is_nan()));
        assert_eq!((col(&rows[3], "iteration"), col(&rows[3], "gripper_std")), (Value::I64(4), Value::F64(0.25)));
        assert!(!dir.path().join(".m.arrow.rewrite").exists());
    }

    #[test]
    fn run_dir_refuses_non_empty_and_checkpoints_publish_atomically() {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::create(&dir.path().join("r")).unwrap();
        fs::write(run.config(), "x").unwrap();
        assert!(RunDir::create(&run.root).is_err());
        let target = run.checkpoint("iter_000001");
        let manifest = serde_json::json!({"iteration": 1});
        publish_checkpoint(&target, &manifest, |d| fs::write(d.join("a"), "1").map_err(|e| e.to_string())).unwrap();
        // A failing fill leaves the published checkpoint untouched.
        let failed = publish_checkpoint(&target, &manifest, |_| Err("boom".into()));
        assert!(failed.is_err());
        assert_eq!(fs::read_to_string(target.join("a")).unwrap(), "1");
        assert_eq!(run.list_checkpoints().unwrap(), vec!["iter_000001".to_string()]);
    }
}
