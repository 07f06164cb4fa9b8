//! LeRobot's parquet files as rows: a projection onto the columns the import reads, the
//! parquet crate's panics on malformed files turned into errors naming the file, and the
//! numeric fields read whatever their physical type.

use crate::action::DIMS;
use crate::{Error, Result};
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::record::reader::RowIter;
use parquet::record::{Field, Row};
use parquet::schema::types::Type;
use std::path::{Path, PathBuf};

/// One parquet row, reduced to what the import needs.
pub(super) struct SourceRow {
    pub(super) episode: u64,
    pub(super) step: u64,
    pub(super) timestamp: f64,
    pub(super) task: u64,
    pub(super) values: [f32; DIMS],
    pub(super) done: Option<bool>,
    pub(super) image: Option<Field>,
}

/// Rows of a parquet file restricted to `columns` (absent ones are an error naming them).
/// The parquet crate (57.3) panics on some malformed files, in the footer reader and in page
/// decoding (found by fuzz/fuzz_targets/lerobot_import.rs): those panics are errors naming
/// the file, here and on every row.
pub(super) fn parquet_rows(path: &Path, columns: &[&str]) -> Result<ParquetRows> {
    let perr = |e: parquet::errors::ParquetError| Error::dataset(path, e.to_string());
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let reader = crate::error::catch_panic(|| SerializedFileReader::new(file))
        .map_err(|why| {
            Error::dataset(
                path,
                format!("malformed parquet file (parquet reader: {why})"),
            )
        })?
        .map_err(perr)?;
    let schema = reader.metadata().file_metadata().schema();
    let fields: Vec<_> = schema
        .get_fields()
        .iter()
        .filter(|f| columns.contains(&f.name()))
        .cloned()
        .collect();
    if fields.len() != columns.len() {
        let have: Vec<&str> = schema.get_fields().iter().map(|f| f.name()).collect();
        let missing: Vec<&&str> = columns.iter().filter(|c| !have.contains(c)).collect();
        return Err(Error::dataset(
            path,
            format!("missing column(s) {missing:?}; the file has {have:?}"),
        ));
    }
    let proj = Type::group_type_builder(schema.name())
        .with_fields(fields)
        .build()
        .map_err(perr)?;
    let rows = RowIter::from_file_into(Box::new(reader))
        .project(Some(proj))
        .map_err(perr)?;
    Ok(ParquetRows {
        rows,
        path: path.to_path_buf(),
        failed: false,
    })
}

/// A parquet file's rows, each decoded with its panics turned into an error naming the file;
/// after the first error it ends (the decoder's state is not to be trusted then).
pub(super) struct ParquetRows {
    rows: RowIter<'static>,
    path: PathBuf,
    failed: bool,
}

impl Iterator for ParquetRows {
    type Item = Result<Row>;

    fn next(&mut self) -> Option<Result<Row>> {
        if self.failed {
            return None;
        }
        let next = crate::error::catch_panic(|| self.rows.next()).unwrap_or_else(|why| {
            Some(Err(parquet::errors::ParquetError::General(format!(
                "malformed parquet data (parquet reader: {why})"
            ))))
        })?;
        let row = next.map_err(|e| Error::dataset(&self.path, e.to_string()));
        self.failed = row.is_err();
        Some(row)
    }
}

pub(super) fn field<'a>(row: &'a Row, name: &str) -> Option<&'a Field> {
    row.get_column_iter()
        .find(|(n, _)| n.as_str() == name)
        .map(|(_, f)| f)
}

/// A numeric parquet value as f64, whatever its physical type (the fuzz target reads the
/// source rows with it too).
pub fn as_f64(f: &Field) -> Option<f64> {
    Some(match f {
        Field::Float(x) => *x as f64,
        Field::Double(x) => *x,
        Field::Float16(x) => f32::from(*x) as f64,
        Field::Byte(x) => *x as f64,
        Field::Short(x) => *x as f64,
        Field::Int(x) => *x as f64,
        Field::Long(x) => *x as f64,
        Field::UByte(x) => *x as f64,
        Field::UShort(x) => *x as f64,
        Field::UInt(x) => *x as f64,
        Field::ULong(x) => *x as f64,
        _ => return None,
    })
}

pub(super) fn as_u64(f: &Field) -> Option<u64> {
    match f {
        Field::Long(x) => u64::try_from(*x).ok(),
        Field::Int(x) => u64::try_from(*x).ok(),
        Field::ULong(x) => Some(*x),
        Field::UInt(x) => Some(*x as u64),
        _ => None,
    }
}

/// A numeric feature as a vector (shape [1] features are stored as scalars).
pub(super) fn as_vec(f: &Field) -> Option<Vec<f64>> {
    match f {
        Field::ListInternal(l) => l.elements().iter().map(as_f64).collect(),
        other => as_f64(other).map(|x| vec![x]),
    }
}
