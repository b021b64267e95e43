//! Kernel chunks of rollout rows -> record batches of [`schema::trajectory_schema`].

use std::sync::Arc;

use arrow_array::{
    new_null_array, ArrayRef, BooleanArray, Float32Array, Int32Array, Int64Array, ListArray, RecordBatch, StringArray,
};
use arrow_buffer::OffsetBuffer;
use arrow_schema::{DataType, Field, SchemaRef};
use bigrasp_orchestrator::export::{ColumnData, RowChunk, RowColumn};

use crate::schema;

/// The columns every row of one export shares.
#[derive(Debug, Clone)]
pub struct Constants {
    pub run_id: String,
    pub phase: String,
    pub checkpoint: String,
    pub iteration: i64,
}

fn scalar_column<'a>(chunk: &'a RowChunk, field: &Field) -> Result<Option<&'a ColumnData>, String> {
    let Some(col) = chunk.column(field.name()) else {
        return Ok(None);
    };
    if col.width.is_some() {
        return Err(format!("column `{}` holds lists; the schema has one {} per row", field.name(), field.data_type()));
    }
    if col.data.len() != chunk.rows {
        return Err(format!("column `{}` has {} values for {} rows", field.name(), col.data.len(), chunk.rows));
    }
    Ok(Some(&col.data))
}

fn list_column(chunk: &RowChunk, col: &RowColumn) -> Result<ArrayRef, String> {
    let width =
        col.width.ok_or_else(|| format!("column `{}` has one value per row; the schema has a list", col.name))?;
    let ColumnData::F32(values) = &col.data else {
        return Err(format!("column `{}` is {}; the schema has list<float32>", col.name, col.data.kind()));
    };
    if values.len() != chunk.rows * width {
        return Err(format!("column `{}` has {} values for {} rows of {width}", col.name, values.len(), chunk.rows));
    }
    let item = Arc::new(Field::new_list_field(DataType::Float32, true));
    let offsets = OffsetBuffer::from_lengths(std::iter::repeat_n(width, chunk.rows));
    let list = ListArray::try_new(item, offsets, Arc::new(Float32Array::from(values.clone())), None)
        .map_err(|e| e.to_string())?;
    Ok(Arc::new(list))
}

fn constant(field: &Field, rows: usize, c: &Constants) -> Option<ArrayRef> {
    Some(match field.name().as_str() {
        schema::RUN_ID => Arc::new(StringArray::from(vec![c.run_id.as_str(); rows])),
        schema::PHASE => Arc::new(StringArray::from(vec![c.phase.as_str(); rows])),
        schema::CHECKPOINT => Arc::new(StringArray::from(vec![c.checkpoint.as_str(); rows])),
        schema::ITERATION => Arc::new(Int64Array::from(vec![c.iteration; rows])),
        _ => return None,
    })
}

/// One record batch of `schema` from a kernel chunk and the export's constant columns.
/// Every kernel column must be in the schema; a nullable schema column the chunk lacks
/// (`object_id` of a task without objects) is all null.
pub fn chunk_batch(schema: &SchemaRef, chunk: &RowChunk, c: &Constants) -> Result<RecordBatch, String> {
    for col in &chunk.columns {
        if schema::TRAJECTORY_CONSTANT_COLUMNS.contains(&col.name.as_str())
            || schema.field_with_name(&col.name).is_err()
        {
            return Err(format!(
                "the kernels returned a column `{}` that the trajectory schema does not have",
                col.name
            ));
        }
    }
    let rows = chunk.rows;
    let mut arrays: Vec<ArrayRef> = Vec::with_capacity(schema.fields().len());
    for field in schema.fields() {
        if let Some(array) = constant(field, rows, c) {
            arrays.push(array);
            continue;
        }
        let array: ArrayRef = match field.data_type() {
            DataType::List(_) => match chunk.column(field.name()) {
                Some(col) => list_column(chunk, col)?,
                None => return Err(format!("the kernels returned no column `{}`", field.name())),
            },
            dtype => match (dtype, scalar_column(chunk, field)?) {
                (_, None) if field.is_nullable() => new_null_array(dtype, rows),
                (_, None) => return Err(format!("the kernels returned no column `{}`", field.name())),
                (DataType::Int32, Some(ColumnData::I64(v))) => Arc::new(
                    v.iter()
                        .map(|&x| {
                            i32::try_from(x).map_err(|_| format!("column `{}`: {x} does not fit int32", field.name()))
                        })
                        .collect::<Result<Int32Array, _>>()?,
                ),
                (DataType::Float32, Some(ColumnData::F32(v))) => Arc::new(Float32Array::from(v.clone())),
                (DataType::Boolean, Some(ColumnData::Bool(v))) => Arc::new(BooleanArray::from(v.clone())),
                (dtype, Some(data)) => {
                    return Err(format!("column `{}` is {}; the schema has {dtype}", field.name(), data.kind()))
                }
            },
        };
        arrays.push(array);
    }
    RecordBatch::try_new(schema.clone(), arrays).map_err(|e| e.to_string())
}
