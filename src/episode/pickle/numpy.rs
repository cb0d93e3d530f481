//! NumPy's pickled constructs, decoded without NumPy: a dtype from its descriptor and state,
//! an array or a scalar from its raw bytes.

use half::f16;
use ndarray::{ArrayD, IxDyn, ShapeBuilder};

use super::budget::Budget;
use super::value::{ArrayData, DType, NdArray};

/// What `numpy.dtype(descr, align, copy)` and the BUILD that follows it said.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct DtypeSpec {
    /// The first argument: `"f4"`, `"U3"`, `"b1"`, maybe with a byte-order prefix.
    pub descr: String,
    /// The state's byte order: `<`, `>`, `|` or `=`.
    pub byteorder: Option<char>,
    /// The state's element size in bytes, for flexible types (`U`, `S`); -1 or absent otherwise.
    pub elsize: Option<i64>,
    /// The state names fields or a subarray: a structured dtype.
    pub structured: bool,
}

/// Why a dtype cannot be used.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) enum DtypeError {
    /// `O`: the elements would be arbitrary pickled objects.
    Object,
    /// A dtype NumPy has and this reader does not decode, described (`'c16' (complex128)`).
    Unsupported(String),
}

/// The dtype a spec names, and whether its data is big-endian.
pub(crate) fn resolve(spec: &DtypeSpec) -> Result<(DType, bool), DtypeError> {
    let unsupported = |why: &str| {
        DtypeError::Unsupported(if why.is_empty() {
            format!("'{}'", spec.descr)
        } else {
            format!("'{}' ({why})", spec.descr)
        })
    };
    if spec.structured {
        return Err(unsupported("structured or subarray dtype"));
    }
    let mut d = spec.descr.as_str();
    let mut order = None;
    if let Some(c @ ('<' | '>' | '|' | '=')) = d.chars().next() {
        order = Some(c);
        d = d.get(1..).unwrap_or_default();
    }
    let order = spec.byteorder.or(order).unwrap_or('=');
    let big = match order {
        '>' => true,
        '<' | '|' => false,
        '=' => cfg!(target_endian = "big"),
        _ => return Err(unsupported("unknown byte order")),
    };
    let mut chars = d.chars();
    let kind = chars.next().ok_or_else(|| unsupported("empty"))?;
    let digits = chars.as_str();
    if !digits.bytes().all(|b| b.is_ascii_digit()) {
        return Err(unsupported(""));
    }
    let size: Option<usize> = if digits.is_empty() {
        None
    } else {
        Some(digits.parse().map_err(|_| unsupported("size too large"))?)
    };
    let dtype = match (kind, size) {
        ('b', Some(1)) | ('?', None) => DType::Bool,
        ('i', Some(1)) => DType::I8,
        ('i', Some(2)) => DType::I16,
        ('i', Some(4)) => DType::I32,
        ('i', Some(8)) => DType::I64,
        ('u', Some(1)) => DType::U8,
        ('u', Some(2)) => DType::U16,
        ('u', Some(4)) => DType::U32,
        ('u', Some(8)) => DType::U64,
        ('f', Some(2)) => DType::F16,
        ('f', Some(4)) => DType::F32,
        ('f', Some(8)) => DType::F64,
        ('U', _) => {
            let chars = match spec.elsize {
                Some(e) if e > 0 => {
                    let e = usize::try_from(e).map_err(|_| unsupported("size too large"))?;
                    if e % 4 != 0 {
                        return Err(unsupported("element size not a multiple of 4"));
                    }
                    e / 4
                }
                _ => size.unwrap_or(0),
            };
            DType::Str { chars }
        }
        ('S' | 'a', _) => {
            let len = match spec.elsize {
                Some(e) if e > 0 => {
                    usize::try_from(e).map_err(|_| unsupported("size too large"))?
                }
                _ => size.unwrap_or(0),
            };
            DType::Bytes { len }
        }
        ('O', _) => return Err(DtypeError::Object),
        ('c', Some(8)) => return Err(unsupported("complex64")),
        ('c', Some(16)) => return Err(unsupported("complex128")),
        ('c', _) => return Err(unsupported("complex")),
        ('f', Some(12 | 16)) => return Err(unsupported("longdouble")),
        ('M', _) => return Err(unsupported("datetime64")),
        ('m', _) => return Err(unsupported("timedelta64")),
        ('V', _) => return Err(unsupported("void")),
        _ => return Err(unsupported("")),
    };
    Ok((dtype, big && dtype.itemsize() > 1))
}

/// Why raw bytes do not make an array.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum DecodeError {
    /// A message for `Malformed`.
    Bad(String),
    /// The budget refused; the error is ready.
    Budget(super::PickleError),
}

impl From<super::PickleError> for DecodeError {
    fn from(e: super::PickleError) -> Self {
        DecodeError::Budget(e)
    }
}

/// The number of elements of `shape`, or why not.
pub(crate) fn element_count(shape: &[usize]) -> Result<usize, DecodeError> {
    shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| DecodeError::Bad(format!("shape {shape:?} has too many elements")))
}

/// An array from NumPy's raw bytes: `fortran` when they are in Fortran order.
pub(crate) fn decode_array(
    dtype: DType,
    big: bool,
    shape: Vec<usize>,
    fortran: bool,
    raw: &[u8],
    budget: &mut Budget,
) -> Result<NdArray, DecodeError> {
    let n = element_count(&shape)?;
    let need = n.checked_mul(dtype.itemsize());
    if need != Some(raw.len()) {
        return Err(DecodeError::Bad(format!(
            "array data has {} bytes but shape {shape:?} of {} needs {}",
            raw.len(),
            dtype.name(),
            need.map_or_else(|| "more than fits in memory".to_string(), |b| b.to_string())
        )));
    }
    let mut data = decode_elements(dtype, big, n, raw, budget)?;
    if fortran && shape.len() > 1 {
        budget.charge(
            n.saturating_mul(elem_size(&data)),
            "reordering a Fortran-order array",
        )?;
        data = to_c_order(data, &shape);
    }
    NdArray::new(dtype, shape, data)
        .ok_or_else(|| DecodeError::Bad("array data does not match its shape".into()))
}

fn elem_size(data: &ArrayData) -> usize {
    use std::mem::size_of;
    match data {
        ArrayData::Bool(_) | ArrayData::I8(_) | ArrayData::U8(_) => 1,
        ArrayData::I16(_) | ArrayData::U16(_) | ArrayData::F16(_) => 2,
        ArrayData::I32(_) | ArrayData::U32(_) | ArrayData::F32(_) => 4,
        ArrayData::I64(_) | ArrayData::U64(_) | ArrayData::F64(_) => 8,
        ArrayData::Str(_) => size_of::<String>(),
        ArrayData::Bytes(_) => size_of::<Vec<u8>>(),
    }
}

macro_rules! fixed {
    ($raw:expr, $big:expr, $t:ty, $n:literal) => {
        $raw.chunks_exact($n)
            .map(|c| {
                let a = <[u8; $n]>::try_from(c).unwrap_or([0; $n]);
                if $big {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                }
            })
            .collect()
    };
}

/// `n` elements from `raw`, whose length is `n * dtype.itemsize()`.
fn decode_elements(
    dtype: DType,
    big: bool,
    n: usize,
    raw: &[u8],
    budget: &mut Budget,
) -> Result<ArrayData, DecodeError> {
    let what = "decoding an array";
    Ok(match dtype {
        DType::Bool => {
            budget.charge(n, what)?;
            ArrayData::Bool(raw.iter().map(|&b| b != 0).collect())
        }
        DType::I8 => {
            budget.charge(n, what)?;
            ArrayData::I8(raw.iter().map(|&b| b as i8).collect())
        }
        DType::U8 => {
            budget.charge(n, what)?;
            ArrayData::U8(raw.to_vec())
        }
        DType::I16 | DType::U16 | DType::F16 => {
            budget.charge(n.saturating_mul(2), what)?;
            match dtype {
                DType::I16 => ArrayData::I16(fixed!(raw, big, i16, 2)),
                DType::U16 => ArrayData::U16(fixed!(raw, big, u16, 2)),
                _ => ArrayData::F16(fixed!(raw, big, f16, 2)),
            }
        }
        DType::I32 | DType::U32 | DType::F32 => {
            budget.charge(n.saturating_mul(4), what)?;
            match dtype {
                DType::I32 => ArrayData::I32(fixed!(raw, big, i32, 4)),
                DType::U32 => ArrayData::U32(fixed!(raw, big, u32, 4)),
                _ => ArrayData::F32(fixed!(raw, big, f32, 4)),
            }
        }
        DType::I64 | DType::U64 | DType::F64 => {
            budget.charge(n.saturating_mul(8), what)?;
            match dtype {
                DType::I64 => ArrayData::I64(fixed!(raw, big, i64, 8)),
                DType::U64 => ArrayData::U64(fixed!(raw, big, u64, 8)),
                _ => ArrayData::F64(fixed!(raw, big, f64, 8)),
            }
        }
        // A decoded element takes at most as many bytes as its raw form (a UCS-4 character is
        // at most 4 bytes of UTF-8): charge the raw size up front.
        DType::Str { chars } => {
            budget.charge(
                n.saturating_mul(std::mem::size_of::<String>())
                    .saturating_add(raw.len()),
                what,
            )?;
            let mut out = Vec::with_capacity(n);
            if chars == 0 {
                out.resize(n, String::new());
            } else {
                for c in raw.chunks_exact(chars.saturating_mul(4)) {
                    out.push(ucs4(c, big)?);
                }
            }
            ArrayData::Str(out)
        }
        DType::Bytes { len } => {
            budget.charge(
                n.saturating_mul(std::mem::size_of::<Vec<u8>>())
                    .saturating_add(raw.len()),
                what,
            )?;
            let mut out = Vec::with_capacity(n);
            if len == 0 {
                out.resize(n, Vec::new());
            } else {
                for c in raw.chunks_exact(len) {
                    let end = c.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
                    out.push(c.get(..end).unwrap_or_default().to_vec());
                }
            }
            ArrayData::Bytes(out)
        }
    })
}

/// One `U` element: UCS-4 code units, trailing NULs stripped.
fn ucs4(c: &[u8], big: bool) -> Result<String, DecodeError> {
    let end = c
        .chunks_exact(4)
        .rposition(|u| u != [0, 0, 0, 0])
        .map_or(0, |i| (i + 1) * 4);
    let units = c.get(..end).unwrap_or_default().chunks_exact(4).map(|u| {
        let a = <[u8; 4]>::try_from(u).unwrap_or([0; 4]);
        if big {
            u32::from_be_bytes(a)
        } else {
            u32::from_le_bytes(a)
        }
    });
    let mut s = String::with_capacity(end);
    for u in units {
        s.push(char::from_u32(u).ok_or_else(|| {
            DecodeError::Bad(format!("'U' array holds 0x{u:x}, which is not a character"))
        })?);
    }
    Ok(s)
}

macro_rules! each_variant {
    ($data:expr, $v:ident => $f:expr) => {
        match $data {
            ArrayData::Bool($v) => ArrayData::Bool($f),
            ArrayData::I8($v) => ArrayData::I8($f),
            ArrayData::I16($v) => ArrayData::I16($f),
            ArrayData::I32($v) => ArrayData::I32($f),
            ArrayData::I64($v) => ArrayData::I64($f),
            ArrayData::U8($v) => ArrayData::U8($f),
            ArrayData::U16($v) => ArrayData::U16($f),
            ArrayData::U32($v) => ArrayData::U32($f),
            ArrayData::U64($v) => ArrayData::U64($f),
            ArrayData::F16($v) => ArrayData::F16($f),
            ArrayData::F32($v) => ArrayData::F32($f),
            ArrayData::F64($v) => ArrayData::F64($f),
            ArrayData::Str($v) => ArrayData::Str($f),
            ArrayData::Bytes($v) => ArrayData::Bytes($f),
        }
    };
}

/// Elements in Fortran order to C order. On a length that does not match `shape` (which the
/// caller has ruled out) the result is empty, and the array is then refused.
fn to_c_order(data: ArrayData, shape: &[usize]) -> ArrayData {
    fn reorder<T>(v: Vec<T>, shape: &[usize]) -> Vec<T> {
        match ArrayD::from_shape_vec(IxDyn(shape).f(), v) {
            Ok(a) => a.into_iter().collect(),
            Err(_) => Vec::new(),
        }
    }
    each_variant!(data, v => reorder(v, shape))
}

/// A NumPy scalar's value.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Scalar {
    Bool(bool),
    Int(i64),
    /// A uint64 past `i64::MAX`.
    BigUint(u64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
}

/// `numpy.core.multiarray.scalar(dtype, raw)`.
pub(crate) fn decode_scalar(
    dtype: DType,
    big: bool,
    raw: &[u8],
    budget: &mut Budget,
) -> Result<Scalar, DecodeError> {
    let a = decode_array(dtype, big, Vec::new(), false, raw, budget)?;
    let bad = || DecodeError::Bad("scalar has no element".into());
    Ok(match a.data() {
        ArrayData::Bool(v) => Scalar::Bool(*v.first().ok_or_else(bad)?),
        ArrayData::I8(v) => Scalar::Int(i64::from(*v.first().ok_or_else(bad)?)),
        ArrayData::I16(v) => Scalar::Int(i64::from(*v.first().ok_or_else(bad)?)),
        ArrayData::I32(v) => Scalar::Int(i64::from(*v.first().ok_or_else(bad)?)),
        ArrayData::I64(v) => Scalar::Int(*v.first().ok_or_else(bad)?),
        ArrayData::U8(v) => Scalar::Int(i64::from(*v.first().ok_or_else(bad)?)),
        ArrayData::U16(v) => Scalar::Int(i64::from(*v.first().ok_or_else(bad)?)),
        ArrayData::U32(v) => Scalar::Int(i64::from(*v.first().ok_or_else(bad)?)),
        ArrayData::U64(v) => {
            let x = *v.first().ok_or_else(bad)?;
            i64::try_from(x).map_or(Scalar::BigUint(x), Scalar::Int)
        }
        ArrayData::F16(v) => Scalar::Float(v.first().ok_or_else(bad)?.to_f64()),
        ArrayData::F32(v) => Scalar::Float(f64::from(*v.first().ok_or_else(bad)?)),
        ArrayData::F64(v) => Scalar::Float(*v.first().ok_or_else(bad)?),
        ArrayData::Str(v) => Scalar::Str(v.first().ok_or_else(bad)?.clone()),
        ArrayData::Bytes(v) => Scalar::Bytes(v.first().ok_or_else(bad)?.clone()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(descr: &str, order: Option<char>, elsize: Option<i64>) -> DtypeSpec {
        DtypeSpec {
            descr: descr.into(),
            byteorder: order,
            elsize,
            structured: false,
        }
    }

    #[test]
    fn dtypes_resolve() {
        assert_eq!(
            resolve(&spec("f4", Some('<'), None)),
            Ok((DType::F32, false))
        );
        assert_eq!(
            resolve(&spec("f4", Some('>'), None)),
            Ok((DType::F32, true))
        );
        assert_eq!(resolve(&spec(">i8", None, None)), Ok((DType::I64, true)));
        assert_eq!(
            resolve(&spec("u1", Some('>'), None)),
            Ok((DType::U8, false))
        );
        assert_eq!(
            resolve(&spec("b1", Some('|'), None)),
            Ok((DType::Bool, false))
        );
        assert_eq!(
            resolve(&spec("U3", Some('<'), Some(12))),
            Ok((DType::Str { chars: 3 }, false))
        );
        assert_eq!(
            resolve(&spec("U", Some('>'), Some(8))),
            Ok((DType::Str { chars: 2 }, true))
        );
        assert_eq!(
            resolve(&spec("S2", Some('|'), Some(2))),
            Ok((DType::Bytes { len: 2 }, false))
        );
        assert_eq!(
            resolve(&spec("O8", Some('|'), None)),
            Err(DtypeError::Object)
        );
        assert_eq!(
            resolve(&spec("c16", Some('<'), None)),
            Err(DtypeError::Unsupported("'c16' (complex128)".into()))
        );
        assert!(resolve(&spec("f4", Some('!'), None)).is_err());
        assert!(resolve(&spec("", None, None)).is_err());
        assert!(resolve(&spec("i99999999999999999999999", None, None)).is_err());
        let mut s = spec("f4", Some('<'), None);
        s.structured = true;
        assert!(resolve(&s).is_err());
    }

    #[test]
    fn arrays_decode_in_c_order() {
        let mut b = Budget::new(1 << 20);
        // [[0, 1, 2], [3, 4, 5]] as big-endian int16, and as Fortran-order little-endian.
        let raw = [0, 0, 0, 1, 0, 2, 0, 3, 0, 4, 0, 5];
        let a = decode_array(DType::I16, true, vec![2, 3], false, &raw, &mut b).unwrap();
        assert_eq!(a.data(), &ArrayData::I16(vec![0, 1, 2, 3, 4, 5]));
        let raw = [0, 0, 3, 0, 1, 0, 4, 0, 2, 0, 5, 0];
        let a = decode_array(DType::I16, false, vec![2, 3], true, &raw, &mut b).unwrap();
        assert_eq!(a.data(), &ArrayData::I16(vec![0, 1, 2, 3, 4, 5]));
        assert!(decode_array(DType::I16, false, vec![2, 2], false, &raw, &mut b).is_err());
        assert!(decode_array(DType::I16, false, vec![usize::MAX, 2], false, &raw, &mut b).is_err());
        let raw = b"a\0\0\0b\0\0\0c\0\0\0\0\0\0\0";
        let a = decode_array(DType::Str { chars: 2 }, false, vec![2], false, raw, &mut b).unwrap();
        assert_eq!(a.to_strings().unwrap(), vec!["ab", "c"]);
        let a = decode_array(DType::Str { chars: 0 }, false, vec![3], false, b"", &mut b).unwrap();
        assert_eq!(a.to_strings().unwrap(), vec!["", "", ""]);
        // Zero-size elements cannot make a huge array past the budget.
        let mut small = Budget::new(1000);
        assert!(matches!(
            decode_array(
                DType::Bytes { len: 0 },
                false,
                vec![1 << 40],
                false,
                b"",
                &mut small
            ),
            Err(DecodeError::Budget(_))
        ));
        assert!(decode_array(
            DType::Str { chars: 1 },
            false,
            vec![1],
            false,
            &[0, 0xd8, 0, 0],
            &mut b
        )
        .is_err());
    }

    #[test]
    fn scalars_decode() {
        let mut b = Budget::new(1 << 20);
        assert_eq!(
            decode_scalar(DType::F32, false, &1.5f32.to_le_bytes(), &mut b),
            Ok(Scalar::Float(1.5))
        );
        assert_eq!(
            decode_scalar(DType::U64, false, &u64::MAX.to_le_bytes(), &mut b),
            Ok(Scalar::BigUint(u64::MAX))
        );
        assert!(decode_scalar(DType::F32, false, &[0, 0], &mut b).is_err());
    }
}
