//! The run directory's tables (metrics, evaluations, preferences) as export batches.

use std::path::Path;
use std::sync::Arc;

use arrow_array::{ArrayRef, BinaryArray, BooleanArray, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow_schema::{DataType, SchemaRef};
use bigrasp_store::{read_table, Row, RunDir, Value};

use crate::schema;
use crate::ExportError;

fn value_type(v: &Value) -> DataType {
    match v {
        Value::F64(_) => DataType::Float64,
        Value::I64(_) => DataType::Int64,
        Value::Bool(_) => DataType::Boolean,
        Value::Str(_) => DataType::Utf8,
        Value::Bytes(_) => DataType::Binary,
    }
}

/// One column of `cells` (None: null) as an array of `dtype`; int64 cells widen to float64.
pub fn column_array(dtype: &DataType, cells: &[Option<&Value>]) -> Result<ArrayRef, String> {
    let bad = |v: &Value| format!("a {} cell in a {dtype} column", value_type(v));
    Ok(match dtype {
        DataType::Float64 => Arc::new(
            cells
                .iter()
                .map(|c| match c {
                    None => Ok(None),
                    Some(Value::F64(x)) => Ok(Some(*x)),
                    Some(Value::I64(x)) => Ok(Some(*x as f64)),
                    Some(v) => Err(bad(v)),
                })
                .collect::<Result<Float64Array, _>>()?,
        ),
        DataType::Int64 => Arc::new(
            cells
                .iter()
                .map(|c| match c {
                    None => Ok(None),
                    Some(Value::I64(x)) => Ok(Some(*x)),
                    Some(v) => Err(bad(v)),
                })
                .collect::<Result<Int64Array, _>>()?,
        ),
        DataType::Boolean => Arc::new(
            cells
                .iter()
                .map(|c| match c {
                    None => Ok(None),
                    Some(Value::Bool(x)) => Ok(Some(*x)),
                    Some(v) => Err(bad(v)),
                })
                .collect::<Result<BooleanArray, _>>()?,
        ),
        DataType::Utf8 => Arc::new(
            cells
                .iter()
                .map(|c| match c {
                    None => Ok(None),
                    Some(Value::Str(x)) => Ok(Some(x.as_str())),
                    Some(v) => Err(bad(v)),
                })
                .collect::<Result<Vec<_>, _>>()?
                .into_iter()
                .collect::<StringArray>(),
        ),
        DataType::Binary => Arc::new(BinaryArray::from(
            cells
                .iter()
                .map(|c| match c {
                    None => Ok(None),
                    Some(Value::Bytes(x)) => Ok(Some(x.as_slice())),
                    Some(v) => Err(bad(v)),
                })
                .collect::<Result<Vec<_>, _>>()?,
        )),
        other => return Err(format!("unsupported column type {other}")),
    })
}

fn get<'a>(row: &'a Row, name: &str) -> Option<&'a Value> {
    row.iter().find(|(k, _)| k == name).map(|(_, v)| v)
}

/// Rows of phases' tables (phase name, rows) as one schema and one batch per phase:
/// `run_id`, `phase`, then the union of the columns (first appearance order), nullable.
pub fn phase_batches(
    run_id: &str,
    phases: &[(String, Vec<Row>)],
    source: &Path,
) -> Result<(SchemaRef, Vec<RecordBatch>), ExportError> {
    let mut columns: Vec<(String, DataType)> = Vec::new();
    for (phase, rows) in phases {
        for row in rows {
            for (name, value) in row {
                let t = value_type(value);
                match columns.iter_mut().find(|(n, _)| n == name) {
                    Some((_, existing)) => {
                        *existing = schema::unify(existing, &t).ok_or_else(|| ExportError::Table {
                            path: source.to_path_buf(),
                            message: format!("column `{name}` is {existing} in one phase and {t} in `{phase}`"),
                        })?;
                    }
                    None => columns.push((name.clone(), t)),
                }
            }
        }
    }
    let schema = schema::table_schema(&columns);
    let mut batches = Vec::new();
    for (phase, rows) in phases {
        if rows.is_empty() {
            continue;
        }
        let n = rows.len();
        let mut arrays: Vec<ArrayRef> =
            vec![Arc::new(StringArray::from(vec![run_id; n])), Arc::new(StringArray::from(vec![phase.as_str(); n]))];
        for (name, t) in &columns {
            let cells: Vec<Option<&Value>> = rows.iter().map(|r| get(r, name)).collect();
            let array = column_array(t, &cells).map_err(|message| ExportError::Table {
                path: source.to_path_buf(),
                message: format!("column `{name}` of phase `{phase}`: {message}"),
            })?;
            arrays.push(array);
        }
        batches.push(RecordBatch::try_new(schema.clone(), arrays).map_err(|e| ExportError::arrow(source, e))?);
    }
    Ok((schema, batches))
}

/// The present tables of `tables` (phase, file name) with their rows, in order.
pub fn read_phase_tables(run: &RunDir, tables: &[(&str, &str)]) -> Result<Vec<(String, Vec<Row>)>, ExportError> {
    let mut out = Vec::new();
    for (phase, file) in tables {
        let path = run.root.join(file);
        if path.is_file() {
            out.push((phase.to_string(), read_table(&path)?));
        }
    }
    Ok(out)
}

/// `preferences.arrow` with `run_id` in front: one batch.
pub fn preference_batch(run_id: &str, rows: &[Row], path: &Path) -> Result<(SchemaRef, RecordBatch), ExportError> {
    let known = schema::preference_columns();
    let mut extra: Vec<(String, DataType)> = Vec::new();
    if let Some(first) = rows.first() {
        for (name, t) in &known {
            match get(first, name) {
                Some(v) if &value_type(v) == t => {}
                Some(v) => {
                    return Err(ExportError::Table {
                        path: path.to_path_buf(),
                        message: format!("column `{name}` is {}, the export expects {t}", value_type(v)),
                    })
                }
                None => {
                    return Err(ExportError::Table {
                        path: path.to_path_buf(),
                        message: format!("no column `{name}` (a file from an older bigrasp?)"),
                    })
                }
            }
        }
        for (name, v) in first {
            if !known.iter().any(|(k, _)| k == name) {
                extra.push((name.clone(), value_type(v)));
            }
        }
    }
    let schema = schema::preferences_schema(&extra);
    let mut arrays: Vec<ArrayRef> = vec![Arc::new(StringArray::from(vec![run_id; rows.len()]))];
    let names = known.iter().map(|(n, t)| (n.to_string(), t.clone())).chain(extra.iter().cloned());
    for (name, t) in names {
        let cells: Vec<Option<&Value>> = rows.iter().map(|r| get(r, &name)).collect();
        if cells.iter().any(Option::is_none) {
            return Err(ExportError::Table {
                path: path.to_path_buf(),
                message: format!("column `{name}` is missing in some rows"),
            });
        }
        arrays.push(column_array(&t, &cells).map_err(|message| ExportError::Table {
            path: path.to_path_buf(),
            message: format!("column `{name}`: {message}"),
        })?);
    }
    let batch = RecordBatch::try_new(schema.clone(), arrays).map_err(|e| ExportError::arrow(path, e))?;
    Ok((schema, batch))
}
