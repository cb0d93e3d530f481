//! Columns of a Parquet file, read with the `parquet` crate's column readers (no Arrow): only
//! the columns asked for, only the rows asked for (whole row groups are skipped).
//!
//! LeRobot's tables hold scalars (`timestamp`, `next.reward`), fixed-size lists of numbers
//! (`observation.state`: Arrow's FixedSizeList, written as a Parquet LIST; older files a plain
//! List), lists of strings (`tasks`), strings, and the Hugging Face Image struct
//! (`{bytes: binary, path: string}`). A column is named by its top-level field; its leaves are
//! found by the first part of their path (names hold dots: `observation.state`).

use std::fs::File;
use std::ops::Range;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

use parquet::basic::Type as Physical;
use parquet::column::reader::{ColumnReader, ColumnReaderImpl};
use parquet::data_type::{ByteArray, DataType};
use parquet::file::reader::{FileReader, SerializedFileReader};

use crate::episode::EpisodeError;

/// An open Parquet file.
pub struct Table {
    path: PathBuf,
    reader: SerializedFileReader<File>,
}

impl std::fmt::Debug for Table {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Table").field("path", &self.path).finish()
    }
}

/// What a column holds per row: its values flattened, and how many each row has.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Column<T> {
    pub values: Vec<T>,
    pub lengths: Vec<usize>,
}

impl<T> Column<T> {
    pub fn rows(&self) -> usize {
        self.lengths.len()
    }
}

/// The error of a file the parquet crate refused (or panicked on).
fn bad(path: &Path, what: impl Into<String>, message: impl std::fmt::Display) -> EpisodeError {
    EpisodeError::invalid(path, what, "a readable Parquet file", message.to_string())
}

/// Runs `f`, turning a panic inside the parquet crate into an error naming the file.
fn guarded<R>(
    path: &Path,
    what: &str,
    f: impl FnOnce() -> Result<R, EpisodeError>,
) -> Result<R, EpisodeError> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(p) => Err(bad(
            path,
            what,
            format!("the Parquet reader failed ({})", panic_text(p)),
        )),
    }
}

/// What a panic said.
fn panic_text(p: Box<dyn std::any::Any + Send>) -> String {
    if let Some(s) = p.downcast_ref::<&str>() {
        s.to_string()
    } else if let Some(s) = p.downcast_ref::<String>() {
        s.clone()
    } else {
        "a panic".to_string()
    }
}

impl Table {
    /// Opens a file and reads its footer.
    pub fn open(path: &Path) -> Result<Table, EpisodeError> {
        let file = File::open(path).map_err(|e| EpisodeError::io(path, e))?;
        let reader = guarded(path, "footer", || {
            SerializedFileReader::new(file).map_err(|e| {
                bad(
                    path,
                    "footer",
                    format!("not a Parquet file, or a cut one ({e})"),
                )
            })
        })?;
        Ok(Table {
            path: path.to_path_buf(),
            reader,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn num_rows(&self) -> usize {
        self.reader.metadata().file_metadata().num_rows().max(0) as usize
    }

    /// The top-level fields, in file order.
    pub fn fields(&self) -> Vec<String> {
        let schema = self.reader.metadata().file_metadata().schema_descr();
        schema
            .root_schema()
            .get_fields()
            .iter()
            .map(|f| f.name().to_string())
            .collect()
    }

    pub fn has(&self, field: &str) -> bool {
        self.fields().iter().any(|f| f == field)
    }

    /// The leaf columns of a top-level field (`sub`: the rest of the path, for a struct's
    /// member: `bytes`).
    fn leaf(&self, field: &str, sub: Option<&str>) -> Result<usize, EpisodeError> {
        let schema = self.reader.metadata().file_metadata().schema_descr();
        let leaves: Vec<usize> = (0..schema.num_columns())
            .filter(|&i| {
                let parts = schema.column(i).path().parts().to_vec();
                parts.first().map(String::as_str) == Some(field)
                    && sub.is_none_or(|s| parts.get(1).map(String::as_str) == Some(s))
            })
            .collect();
        match leaves.as_slice() {
            [one] => Ok(*one),
            [] => Err(EpisodeError::missing(
                &self.path,
                format!(
                    "column '{}{}' (the file has: {})",
                    field,
                    sub.map(|s| format!(".{s}")).unwrap_or_default(),
                    self.fields().join(", ")
                ),
            )),
            _ => Err(EpisodeError::invalid(
                &self.path,
                format!("column '{field}'"),
                "a column of numbers, strings or a list of them",
                format!("{} leaf columns (a struct)", leaves.len()),
            )),
        }
    }

    /// The row groups overlapping `rows`: (index, rows to skip in it, rows to read from it).
    fn groups(&self, rows: &Range<usize>) -> Vec<(usize, usize, usize)> {
        let mut out = Vec::new();
        let mut start = 0usize;
        for (i, rg) in self.reader.metadata().row_groups().iter().enumerate() {
            let n = rg.num_rows().max(0) as usize;
            let (a, b) = (start, start + n);
            let lo = rows.start.max(a);
            let hi = rows.end.min(b);
            if lo < hi {
                out.push((i, lo - a, hi - lo));
            }
            start = b;
        }
        out
    }

    /// Reads `rows` of a leaf column: per row, its values (`None` for a null element or row
    /// of a scalar column; nothing for an empty or null list).
    fn read_leaf<T: DataType, V>(
        &self,
        leaf: usize,
        rows: Range<usize>,
        get: fn(ColumnReader) -> Option<ColumnReaderImpl<T>>,
        conv: impl Fn(&T::T) -> V,
        null: V,
    ) -> Result<Column<V>, EpisodeError>
    where
        V: Clone,
        T::T: Clone,
    {
        let what = self.leaf_name(leaf);
        guarded(&self.path, &what, || {
            if rows.end > self.num_rows() {
                return Err(EpisodeError::invalid(
                    &self.path,
                    format!("rows {}..{}", rows.start, rows.end),
                    format!("rows within the file's {}", self.num_rows()),
                    "rows past its end",
                ));
            }
            let schema = self.reader.metadata().file_metadata().schema_descr();
            let descr = schema.column(leaf);
            let max_def = descr.max_def_level();
            let max_rep = descr.max_rep_level();
            // An optional element of a list: a null inside the list (def = max - 1).
            let elem_nullable = descr.self_type().is_optional();
            let mut out = Column {
                values: Vec::new(),
                lengths: Vec::with_capacity(rows.len()),
            };
            for (g, skip, n) in self.groups(&rows) {
                let rg = self
                    .reader
                    .get_row_group(g)
                    .map_err(|e| bad(&self.path, &what, e))?;
                let cr = rg
                    .get_column_reader(leaf)
                    .map_err(|e| bad(&self.path, &what, e))?;
                let mut typed = get(cr).ok_or_else(|| {
                    bad(&self.path, &what, "the column's type changed between reads")
                })?;
                if skip > 0 {
                    let skipped = typed
                        .skip_records(skip)
                        .map_err(|e| bad(&self.path, &what, e))?;
                    if skipped != skip {
                        return Err(bad(&self.path, &what, "fewer rows than its footer says"));
                    }
                }
                let mut values: Vec<T::T> = Vec::new();
                let mut def: Vec<i16> = Vec::new();
                let mut rep: Vec<i16> = Vec::new();
                let mut got = 0;
                while got < n {
                    let (r, _, _) = typed
                        .read_records(
                            n - got,
                            (max_def > 0).then_some(&mut def),
                            (max_rep > 0).then_some(&mut rep),
                            &mut values,
                        )
                        .map_err(|e| bad(&self.path, &what, e))?;
                    if r == 0 {
                        return Err(bad(&self.path, &what, "fewer rows than its footer says"));
                    }
                    got += r;
                }
                // Walk the levels: a record starts at rep 0.
                let mut vi = 0usize;
                let levels = if max_def > 0 { def.len() } else { values.len() };
                let mut len_here: Option<usize> = None;
                for li in 0..levels {
                    let d = if max_def > 0 { def[li] } else { 0 };
                    let r = if max_rep > 0 { rep[li] } else { 0 };
                    if r == 0 {
                        if let Some(l) = len_here.take() {
                            out.lengths.push(l);
                        }
                        len_here = Some(0);
                    }
                    let l = len_here.as_mut().expect("a record has begun");
                    if d == max_def {
                        out.values.push(conv(&values[vi]));
                        vi += 1;
                        *l += 1;
                    } else if max_rep == 0 || (elem_nullable && d == max_def - 1) {
                        // A null scalar, or a null element inside a list.
                        out.values.push(null.clone());
                        *l += 1;
                    }
                    // Otherwise an empty or null list: no element.
                }
                if let Some(l) = len_here {
                    out.lengths.push(l);
                }
            }
            if out.lengths.len() != rows.len() {
                return Err(bad(
                    &self.path,
                    &what,
                    format!(
                        "{} rows read where {} were asked for",
                        out.lengths.len(),
                        rows.len()
                    ),
                ));
            }
            Ok(out)
        })
    }

    fn leaf_name(&self, leaf: usize) -> String {
        let schema = self.reader.metadata().file_metadata().schema_descr();
        format!("column '{}'", schema.column(leaf).path().parts()[0])
    }

    /// A column of numbers (or booleans, as 0 and 1), scalar or list, as f64 (NaN for a null).
    pub fn read_f64(&self, field: &str, rows: Range<usize>) -> Result<Column<f64>, EpisodeError> {
        let leaf = self.leaf(field, None)?;
        let schema = self.reader.metadata().file_metadata().schema_descr();
        let nan = f64::NAN;
        match schema.column(leaf).physical_type() {
            Physical::FLOAT => self.read_leaf(
                leaf,
                rows,
                <parquet::data_type::FloatType as DataType>::get_column_reader,
                |&v: &f32| v as f64,
                nan,
            ),
            Physical::DOUBLE => self.read_leaf(
                leaf,
                rows,
                <parquet::data_type::DoubleType as DataType>::get_column_reader,
                |&v: &f64| v,
                nan,
            ),
            Physical::INT32 => self.read_leaf(
                leaf,
                rows,
                <parquet::data_type::Int32Type as DataType>::get_column_reader,
                |&v: &i32| v as f64,
                nan,
            ),
            Physical::INT64 => self.read_leaf(
                leaf,
                rows,
                <parquet::data_type::Int64Type as DataType>::get_column_reader,
                |&v: &i64| v as f64,
                nan,
            ),
            Physical::BOOLEAN => self.read_leaf(
                leaf,
                rows,
                <parquet::data_type::BoolType as DataType>::get_column_reader,
                |&v: &bool| if v { 1.0 } else { 0.0 },
                nan,
            ),
            other => Err(EpisodeError::invalid(
                &self.path,
                format!("column '{field}'"),
                "numbers or booleans",
                format!("Parquet type {other}"),
            )),
        }
    }

    /// A column of integers (one per row, a null is an error), as i64.
    pub fn read_i64(&self, field: &str, rows: Range<usize>) -> Result<Vec<i64>, EpisodeError> {
        let c = self.read_f64(field, rows)?;
        if c.lengths.iter().any(|&l| l != 1) || c.values.iter().any(|v| !v.is_finite()) {
            return Err(EpisodeError::invalid(
                &self.path,
                format!("column '{field}'"),
                "one integer per row",
                "a list, or a null",
            ));
        }
        Ok(c.values.iter().map(|&v| v as i64).collect())
    }

    /// A column of strings, or lists of strings, per row.
    pub fn read_strings(
        &self,
        field: &str,
        rows: Range<usize>,
    ) -> Result<Vec<Vec<String>>, EpisodeError> {
        let leaf = self.leaf(field, None)?;
        let c = self.read_bytes_leaf(leaf, rows)?;
        let mut out = Vec::with_capacity(c.rows());
        let mut it = c.values.into_iter();
        for l in c.lengths {
            out.push(
                (&mut it)
                    .take(l)
                    .map(|b| String::from_utf8_lossy(&b.unwrap_or_default()).into_owned())
                    .collect(),
            );
        }
        Ok(out)
    }

    /// The bytes of a binary column (or of a struct's binary member, `sub`), per row.
    pub fn read_binary(
        &self,
        field: &str,
        sub: Option<&str>,
        rows: Range<usize>,
    ) -> Result<Column<Option<Vec<u8>>>, EpisodeError> {
        let leaf = self.leaf(field, sub)?;
        self.read_bytes_leaf(leaf, rows)
    }

    fn read_bytes_leaf(
        &self,
        leaf: usize,
        rows: Range<usize>,
    ) -> Result<Column<Option<Vec<u8>>>, EpisodeError> {
        let schema = self.reader.metadata().file_metadata().schema_descr();
        match schema.column(leaf).physical_type() {
            Physical::BYTE_ARRAY => self.read_leaf(
                leaf,
                rows,
                <parquet::data_type::ByteArrayType as DataType>::get_column_reader,
                |v: &ByteArray| Some(v.data().to_vec()),
                None,
            ),
            other => Err(EpisodeError::invalid(
                &self.path,
                self.leaf_name(leaf),
                "strings or bytes",
                format!("Parquet type {other}"),
            )),
        }
    }
}
