//! Parquet I/O every stage shares: atomic writes (temp name, then rename), the writer settings,
//! and reading a file back batch by batch.

use std::fs::{self, File};
use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context, Result};
use arrow_array::RecordBatch;
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;
use std::sync::Arc;

use super::util;

/// How a parquet file is compressed: an archive is kept for months (zstd, ~30 % smaller);
/// stage artefacts are rewritten every run and read once (snappy: zstd's per-page decoder
/// set-up showed at 6 % of a run in profiles).
#[derive(Clone, Copy)]
pub enum Codec {
    Archive,
    Fast,
}

/// Dictionary pages only for the string columns (they repeat: ids, names; dictionary-encoding
/// floats cost more time than it saved space on our data).
fn writer_props(codec: Codec, schema: &Schema) -> WriterProperties {
    let compression = match codec {
        Codec::Archive => Compression::ZSTD(ZstdLevel::try_new(1).expect("valid zstd level")),
        Codec::Fast => Compression::SNAPPY,
    };
    // Row groups of 128k rows bound the writer's buffer (memory stays flat as inputs grow).
    let mut b =
        WriterProperties::builder().set_compression(compression).set_dictionary_enabled(false).set_max_row_group_row_count(Some(131_072));
    for f in schema.fields().iter().filter(|f| f.data_type() == &DataType::Utf8) {
        b = b.set_column_dictionary_enabled(f.name().as_str().into(), true);
    }
    b.build()
}

/// Writes record batches to `dest` atomically.
pub fn write_parquet_batches_atomic(dest: &Path, schema: arrow_schema::SchemaRef, batches: &[RecordBatch], codec: Codec) -> Result<()> {
    util::write_atomic(dest, |f| {
        let props = writer_props(codec, &schema);
        let mut w = ArrowWriter::try_new(f, schema, Some(props))?;
        for b in batches {
            w.write(b)?;
        }
        w.close()?;
        Ok(())
    })
}

/// A small stage artefact written in one go.
pub fn write_parquet_atomic(dest: &Path, batch: &RecordBatch) -> Result<()> {
    write_parquet_batches_atomic(dest, batch.schema(), std::slice::from_ref(batch), Codec::Fast)
}

/// A stage artefact written in row groups as data arrives, committed by rename on `finish`.
pub struct StreamingParquet {
    tmp: PathBuf,
    dest: PathBuf,
    writer: Option<ArrowWriter<File>>,
}

impl StreamingParquet {
    pub fn create(dest: &Path, schema: arrow_schema::SchemaRef) -> Result<Self> {
        if let Some(p) = dest.parent() {
            fs::create_dir_all(p)?;
        }
        let tmp = util::temp_path_for(dest);
        let f = File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        let props = writer_props(Codec::Fast, &schema);
        let writer = ArrowWriter::try_new(f, schema, Some(props))?;
        Ok(Self { tmp, dest: dest.to_path_buf(), writer: Some(writer) })
    }

    pub fn write(&mut self, batch: &RecordBatch) -> Result<()> {
        if batch.num_rows() > 0 {
            self.writer.as_mut().ok_or_else(|| anyhow!("writer closed"))?.write(batch)?;
        }
        Ok(())
    }

    pub fn finish(mut self) -> Result<()> {
        let w = self.writer.take().ok_or_else(|| anyhow!("writer closed"))?;
        w.close()?;
        File::open(&self.tmp)?.sync_all()?;
        util::commit_temp(&self.tmp, &self.dest)
    }
}

impl Drop for StreamingParquet {
    fn drop(&mut self) {
        if self.writer.is_some() {
            let _ = fs::remove_file(&self.tmp);
        }
    }
}

/// A column of a batch by name, as its concrete array type.
pub fn column<'a, T: 'static>(b: &'a RecordBatch, name: &str) -> Result<&'a T> {
    b.column_by_name(name)
        .ok_or_else(|| anyhow!("missing column {name:?}"))?
        .as_any()
        .downcast_ref::<T>()
        .ok_or_else(|| anyhow!("column {name:?} has an unexpected type"))
}

/// A parquet file's batches, each error naming the file.
pub fn read_batches(path: &Path) -> Result<impl Iterator<Item = Result<RecordBatch>>> {
    let file = std::fs::File::open(path).with_context(|| format!("opening {}", path.display()))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .with_context(|| format!("reading {}", path.display()))?
        .with_batch_size(65_536)
        .build()?;
    let p = path.display().to_string();
    Ok(reader.map(move |b| b.with_context(|| format!("reading {p}"))))
}

/// A schema of `fields`, each with its unit and meaning from `dictionary` (column, unit,
/// meaning) as parquet field metadata (`unit`, `description`; pyarrow, polars and DuckDB show it).
pub fn documented(fields: Vec<Field>, dictionary: &[(&str, &str, &str)]) -> SchemaRef {
    let fields: Vec<Field> = fields
        .into_iter()
        .map(|f| match dictionary.iter().find(|(n, ..)| *n == f.name()) {
            Some((_, unit, meaning)) => {
                let mut md = std::collections::HashMap::from([("description".to_string(), meaning.to_string())]);
                if !unit.is_empty() {
                    md.insert("unit".into(), unit.to_string());
                }
                f.with_metadata(md)
            }
            None => f,
        })
        .collect();
    Arc::new(Schema::new(fields))
}
