//! What a decoded pickle is: a tree of [`Value`]s, with NumPy arrays as [`NdArray`].

use std::fmt;
use std::sync::Arc;

use half::f16;
use ndarray::{Array1, ArrayD, ArrayViewD, IxDyn};

/// A decoded Python object. Only what the pickle machine can build without executing
/// anything: the builtin scalars and containers, and NumPy arrays.
///
/// - `set` and `frozenset` are both [`Value::Set`]; `bytes` and `bytearray` both
///   [`Value::Bytes`]; `dict` and `collections.OrderedDict` both [`Value::Dict`], in insertion
///   order, duplicate keys merged as Python does (the last value wins, at the first position).
/// - NumPy scalars (`np.float32(1.5)`, `np.int64(3)`, `np.bool_(True)`, `np.str_`, `np.bytes_`)
///   become the plain [`Value::Float`], [`Value::Int`], [`Value::Bool`], [`Value::Str`],
///   [`Value::Bytes`]; a `uint64` scalar past `i64::MAX` becomes [`Value::BigInt`].
/// - A `numpy.dtype` object on its own becomes [`Value::Str`] of its name (`"float32"`).
/// - Python ints outside `i64` are [`Value::BigInt`], in decimal.
/// - Protocol-0/1 `STRING` opcodes (Python 2 `str`) give [`Value::Str`] when ASCII (as Python 3
///   loads them by default) and [`Value::Bytes`] otherwise.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    /// A Python int outside `i64`, in decimal (`"-1180591620717411303424"`).
    BigInt(String),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    List(Vec<Value>),
    Tuple(Vec<Value>),
    Set(Vec<Value>),
    /// Key-value pairs in insertion order.
    Dict(Vec<(Value, Value)>),
    Array(NdArray),
}

impl Value {
    /// The Python type's name, for messages: `"dict"`, `"str"`, `"ndarray"`, ...
    pub fn type_name(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool(_) => "bool",
            Value::Int(_) | Value::BigInt(_) => "int",
            Value::Float(_) => "float",
            Value::Str(_) => "str",
            Value::Bytes(_) => "bytes",
            Value::List(_) => "list",
            Value::Tuple(_) => "tuple",
            Value::Set(_) => "set",
            Value::Dict(_) => "dict",
            Value::Array(_) => "ndarray",
        }
    }

    /// For a dict: the value under the str key `key`.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Dict(entries) => entries
                .iter()
                .find(|(k, _)| matches!(k, Value::Str(s) if s == key))
                .map(|(_, v)| v),
            _ => None,
        }
    }

    /// Follows a `/`-separated path of str keys through nested dicts (`"steps/attn/self"`).
    /// The empty path is `self`.
    pub fn get_path(&self, path: &str) -> Option<&Value> {
        path.split('/')
            .filter(|p| !p.is_empty())
            .try_fold(self, |v, key| v.get(key))
    }

    pub fn is_none(&self) -> bool {
        matches!(self, Value::None)
    }
    pub fn is_dict(&self) -> bool {
        matches!(self, Value::Dict(_))
    }

    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }
    /// An int (not a bool: `True` is no int here).
    pub fn as_i64(&self) -> Option<i64> {
        match self {
            Value::Int(i) => Some(*i),
            _ => None,
        }
    }
    /// A float, or an int as a float.
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Float(x) => Some(*x),
            Value::Int(i) => Some(*i as f64),
            _ => None,
        }
    }
    pub fn as_bool(&self) -> Option<bool> {
        match self {
            Value::Bool(b) => Some(*b),
            _ => None,
        }
    }
    pub fn as_bytes(&self) -> Option<&[u8]> {
        match self {
            Value::Bytes(b) => Some(b),
            _ => None,
        }
    }
    /// The items of a list or a tuple.
    pub fn as_list(&self) -> Option<&[Value]> {
        match self {
            Value::List(v) | Value::Tuple(v) => Some(v),
            _ => None,
        }
    }
    /// The entries of a dict, in insertion order.
    pub fn as_dict(&self) -> Option<&[(Value, Value)]> {
        match self {
            Value::Dict(v) => Some(v),
            _ => None,
        }
    }
    /// The entries of a dict whose keys are str, in insertion order; entries with other keys
    /// are skipped.
    pub fn str_entries(&self) -> impl Iterator<Item = (&str, &Value)> {
        self.as_dict()
            .unwrap_or(&[])
            .iter()
            .filter_map(|(k, v)| k.as_str().map(|k| (k, v)))
    }
    pub fn as_array(&self) -> Option<&NdArray> {
        match self {
            Value::Array(a) => Some(a),
            _ => None,
        }
    }
    /// A list or tuple whose items are all str.
    pub fn as_str_list(&self) -> Option<Vec<&str>> {
        self.as_list()?.iter().map(Value::as_str).collect()
    }
}

/// Python-like, shortened: arrays show dtype and shape, long containers are cut, and so is
/// nesting past 16 levels (`...`).
impl fmt::Display for Value {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.show(f, 0)
    }
}

impl Value {
    fn show(&self, f: &mut fmt::Formatter<'_>, depth: usize) -> fmt::Result {
        const MAX_ITEMS: usize = 16;
        const MAX_DEPTH: usize = 16;
        let seq = |f: &mut fmt::Formatter<'_>, open: &str, close: &str, items: &[Value]| {
            f.write_str(open)?;
            if depth >= MAX_DEPTH && !items.is_empty() {
                f.write_str("...")?;
                return f.write_str(close);
            }
            for (i, v) in items.iter().take(MAX_ITEMS).enumerate() {
                if i > 0 {
                    f.write_str(", ")?;
                }
                v.show(f, depth + 1)?;
            }
            if items.len() > MAX_ITEMS {
                write!(f, ", ... ({} items)", items.len())?;
            }
            f.write_str(close)
        };
        match self {
            Value::None => f.write_str("None"),
            Value::Bool(true) => f.write_str("True"),
            Value::Bool(false) => f.write_str("False"),
            Value::Int(i) => write!(f, "{i}"),
            Value::BigInt(s) => f.write_str(s),
            Value::Float(x) => write!(f, "{x:?}"),
            Value::Str(s) => write!(f, "{s:?}"),
            Value::Bytes(b) => {
                f.write_str("b\"")?;
                for &c in b.iter().take(64) {
                    write!(f, "{}", std::ascii::escape_default(c))?;
                }
                if b.len() > 64 {
                    write!(f, "... ({} bytes)", b.len())?;
                }
                f.write_str("\"")
            }
            Value::List(v) => seq(f, "[", "]", v),
            Value::Tuple(v) if v.len() == 1 => seq(f, "(", ",)", v),
            Value::Tuple(v) => seq(f, "(", ")", v),
            Value::Set(v) if v.is_empty() => f.write_str("set()"),
            Value::Set(v) => seq(f, "{", "}", v),
            Value::Dict(entries) => {
                f.write_str("{")?;
                if depth >= MAX_DEPTH && !entries.is_empty() {
                    return f.write_str("...}");
                }
                for (i, (k, v)) in entries.iter().take(MAX_ITEMS).enumerate() {
                    if i > 0 {
                        f.write_str(", ")?;
                    }
                    k.show(f, depth + 1)?;
                    f.write_str(": ")?;
                    v.show(f, depth + 1)?;
                }
                if entries.len() > MAX_ITEMS {
                    write!(f, ", ... ({} entries)", entries.len())?;
                }
                f.write_str("}")
            }
            Value::Array(a) => write!(f, "{a}"),
        }
    }
}

/// The element type of an [`NdArray`]. Byte order is gone: data is native-endian once
/// decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DType {
    Bool,
    I8,
    I16,
    I32,
    I64,
    U8,
    U16,
    U32,
    U64,
    F16,
    F32,
    F64,
    /// NumPy `U<chars>`: fixed-length UCS-4 strings.
    Str {
        chars: usize,
    },
    /// NumPy `S<len>`: fixed-length byte strings.
    Bytes {
        len: usize,
    },
}

impl DType {
    /// NumPy's name: `"float32"`, `"uint8"`, `"bool"`; `"U5"` and `"S3"` for strings.
    pub fn name(&self) -> String {
        match self {
            DType::Str { chars } => format!("U{chars}"),
            DType::Bytes { len } => format!("S{len}"),
            other => other.numeric_name().to_string(),
        }
    }
    fn numeric_name(&self) -> &'static str {
        match self {
            DType::Bool => "bool",
            DType::I8 => "int8",
            DType::I16 => "int16",
            DType::I32 => "int32",
            DType::I64 => "int64",
            DType::U8 => "uint8",
            DType::U16 => "uint16",
            DType::U32 => "uint32",
            DType::U64 => "uint64",
            DType::F16 => "float16",
            DType::F32 => "float32",
            DType::F64 => "float64",
            DType::Str { .. } => "str",
            DType::Bytes { .. } => "bytes",
        }
    }
    /// Bytes per element as NumPy stores it.
    pub fn itemsize(&self) -> usize {
        match self {
            DType::Bool | DType::I8 | DType::U8 => 1,
            DType::I16 | DType::U16 | DType::F16 => 2,
            DType::I32 | DType::U32 | DType::F32 => 4,
            DType::I64 | DType::U64 | DType::F64 => 8,
            DType::Str { chars } => chars.saturating_mul(4),
            DType::Bytes { len } => *len,
        }
    }
    pub fn is_float(&self) -> bool {
        matches!(self, DType::F16 | DType::F32 | DType::F64)
    }
    pub fn is_integer(&self) -> bool {
        matches!(
            self,
            DType::I8
                | DType::I16
                | DType::I32
                | DType::I64
                | DType::U8
                | DType::U16
                | DType::U32
                | DType::U64
        )
    }
    /// Bool, integer or float.
    pub fn is_numeric(&self) -> bool {
        *self == DType::Bool || self.is_integer() || self.is_float()
    }
    pub fn is_string(&self) -> bool {
        matches!(self, DType::Str { .. } | DType::Bytes { .. })
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

/// The elements of an [`NdArray`], native-endian, in C (row-major) order.
#[derive(Debug, Clone, PartialEq)]
pub enum ArrayData {
    Bool(Vec<bool>),
    I8(Vec<i8>),
    I16(Vec<i16>),
    I32(Vec<i32>),
    I64(Vec<i64>),
    U8(Vec<u8>),
    U16(Vec<u16>),
    U32(Vec<u32>),
    U64(Vec<u64>),
    F16(Vec<f16>),
    F32(Vec<f32>),
    F64(Vec<f64>),
    /// `U` arrays, trailing NULs stripped as NumPy does.
    Str(Vec<String>),
    /// `S` arrays, trailing NULs stripped as NumPy does.
    Bytes(Vec<Vec<u8>>),
}

impl ArrayData {
    pub fn len(&self) -> usize {
        match self {
            ArrayData::Bool(v) => v.len(),
            ArrayData::I8(v) => v.len(),
            ArrayData::I16(v) => v.len(),
            ArrayData::I32(v) => v.len(),
            ArrayData::I64(v) => v.len(),
            ArrayData::U8(v) => v.len(),
            ArrayData::U16(v) => v.len(),
            ArrayData::U32(v) => v.len(),
            ArrayData::U64(v) => v.len(),
            ArrayData::F16(v) => v.len(),
            ArrayData::F32(v) => v.len(),
            ArrayData::F64(v) => v.len(),
            ArrayData::Str(v) => v.len(),
            ArrayData::Bytes(v) => v.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A NumPy array, decoded: native-endian, C order whatever order it was pickled in. Cloning
/// is cheap (the elements are shared).
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    dtype: DType,
    shape: Vec<usize>,
    data: Arc<ArrayData>,
}

/// An array's dtype is not what the caller asked for.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("expected an array of {expected}, found dtype {found}")]
pub struct WrongDtype {
    /// What was asked for: `"a numeric dtype"`, `"uint8"`, ...
    pub expected: &'static str,
    /// The array's dtype name.
    pub found: String,
}

/// `index` is past the first axis of the array (or the array is 0-d).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SelectError {
    #[error("{0}")]
    WrongDtype(WrongDtype),
    #[error("{}", out_of_range(*index, shape))]
    OutOfRange { index: usize, shape: Vec<usize> },
}

fn out_of_range(index: usize, shape: &[usize]) -> String {
    if shape.is_empty() {
        format!("cannot take index {index} of a 0-d array")
    } else {
        format!("index {index} is out of range for the first axis of an array of shape {shape:?}")
    }
}

impl From<WrongDtype> for SelectError {
    fn from(e: WrongDtype) -> Self {
        SelectError::WrongDtype(e)
    }
}

/// Element types an [`NdArray`] can be viewed as without copying: [`NdArray::view`].
pub trait Element: Sized + sealed::Sealed {
    #[doc(hidden)]
    fn slice(data: &ArrayData) -> Option<&[Self]>;
}

mod sealed {
    pub trait Sealed {}
}

macro_rules! element {
    ($($t:ty => $variant:ident),* $(,)?) => {
        $(
            impl sealed::Sealed for $t {}
            impl Element for $t {
                fn slice(data: &ArrayData) -> Option<&[Self]> {
                    match data {
                        ArrayData::$variant(v) => Some(v),
                        _ => None,
                    }
                }
            }
        )*
    };
}

element!(
    bool => Bool, i8 => I8, i16 => I16, i32 => I32, i64 => I64,
    u8 => U8, u16 => U16, u32 => U32, u64 => U64,
    f16 => F16, f32 => F32, f64 => F64,
    String => Str, Vec<u8> => Bytes,
);

/// Applies `$f` to the numeric vector inside `$data`, as `$v`; `$other` for strings.
macro_rules! numeric {
    ($data:expr, $v:ident => $f:expr, $other:expr) => {
        match $data {
            ArrayData::Bool($v) => $f,
            ArrayData::I8($v) => $f,
            ArrayData::I16($v) => $f,
            ArrayData::I32($v) => $f,
            ArrayData::I64($v) => $f,
            ArrayData::U8($v) => $f,
            ArrayData::U16($v) => $f,
            ArrayData::U32($v) => $f,
            ArrayData::U64($v) => $f,
            ArrayData::F16($v) => $f,
            ArrayData::F32($v) => $f,
            ArrayData::F64($v) => $f,
            ArrayData::Str(_) | ArrayData::Bytes(_) => $other,
        }
    };
}

/// Lossless or lossy widening to f64, as NumPy's `astype(np.float64)`.
trait ToF64: Copy {
    fn f64(self) -> f64;
}
macro_rules! to_f64_as {
    ($($t:ty),*) => { $(impl ToF64 for $t { fn f64(self) -> f64 { self as f64 } })* };
}
to_f64_as!(i8, i16, i32, i64, u8, u16, u32, u64, f32, f64);
impl ToF64 for bool {
    fn f64(self) -> f64 {
        if self {
            1.0
        } else {
            0.0
        }
    }
}
impl ToF64 for f16 {
    fn f64(self) -> f64 {
        self.to_f64()
    }
}

impl NdArray {
    /// Builds an array from elements in C order. `None` when the data's length is not the
    /// product of `shape`, or its variant does not match `dtype`.
    pub fn new(dtype: DType, shape: Vec<usize>, data: ArrayData) -> Option<NdArray> {
        let n = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d))?;
        let matches = matches!(
            (&data, dtype),
            (ArrayData::Bool(_), DType::Bool)
                | (ArrayData::I8(_), DType::I8)
                | (ArrayData::I16(_), DType::I16)
                | (ArrayData::I32(_), DType::I32)
                | (ArrayData::I64(_), DType::I64)
                | (ArrayData::U8(_), DType::U8)
                | (ArrayData::U16(_), DType::U16)
                | (ArrayData::U32(_), DType::U32)
                | (ArrayData::U64(_), DType::U64)
                | (ArrayData::F16(_), DType::F16)
                | (ArrayData::F32(_), DType::F32)
                | (ArrayData::F64(_), DType::F64)
                | (ArrayData::Str(_), DType::Str { .. })
                | (ArrayData::Bytes(_), DType::Bytes { .. })
        );
        (matches && data.len() == n).then(|| NdArray {
            dtype,
            shape,
            data: Arc::new(data),
        })
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }
    pub fn ndim(&self) -> usize {
        self.shape.len()
    }
    /// The number of elements.
    pub fn len(&self) -> usize {
        self.data.len()
    }
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }
    /// The elements, in C order.
    pub fn data(&self) -> &ArrayData {
        &self.data
    }

    /// A view of the elements without copying, when `T` is the array's element type:
    /// `a.view::<f32>()` for a float32 array.
    pub fn view<T: Element>(&self) -> Option<ArrayViewD<'_, T>> {
        ArrayViewD::from_shape(IxDyn(&self.shape), T::slice(&self.data)?).ok()
    }

    fn wrong(&self, expected: &'static str) -> WrongDtype {
        WrongDtype {
            expected,
            found: self.dtype.name(),
        }
    }

    fn shaped<T>(shape: &[usize], v: Vec<T>) -> ArrayD<T> {
        // The length always matches the shape (checked on construction): the empty fallback
        // is never taken.
        ArrayD::from_shape_vec(IxDyn(shape), v)
            .unwrap_or_else(|_| Array1::from_vec(Vec::new()).into_dyn())
    }

    /// Every element as f64 (bool as 0/1), in C order. Strings are refused.
    pub fn to_f64(&self) -> Result<ArrayD<f64>, WrongDtype> {
        let v = self.f64_range(0, self.len())?;
        Ok(Self::shaped(&self.shape, v))
    }

    /// Every element as f32 (lossy for float64 and wide integers). Strings are refused.
    pub fn to_f32(&self) -> Result<ArrayD<f32>, WrongDtype> {
        let v: Vec<f32> = self
            .f64_range(0, self.len())?
            .into_iter()
            .map(|x| x as f32)
            .collect();
        Ok(Self::shaped(&self.shape, v))
    }

    /// `self[index]` (one index along the first axis) as f64: the rank drops by one.
    pub fn to_f64_at(&self, index: usize) -> Result<ArrayD<f64>, SelectError> {
        let (start, len, shape) = self.sub(index)?;
        let v = self.f64_range(start, len)?;
        Ok(Self::shaped(shape, v))
    }

    fn f64_range(&self, start: usize, len: usize) -> Result<Vec<f64>, WrongDtype> {
        let end = start.saturating_add(len);
        numeric!(
            &*self.data,
            v => Ok(v.get(start..end).unwrap_or(&[]).iter().map(|x| x.f64()).collect()),
            Err(self.wrong("a numeric dtype"))
        )
    }

    /// The start, length and shape of `self[index]` in the data.
    fn sub(&self, index: usize) -> Result<(usize, usize, &[usize]), SelectError> {
        let out_of_range = || SelectError::OutOfRange {
            index,
            shape: self.shape.clone(),
        };
        let (&first, rest) = self.shape.split_first().ok_or_else(out_of_range)?;
        if index >= first {
            return Err(out_of_range());
        }
        // The product of the whole shape fits in usize (checked on construction), so do these.
        let len = rest.iter().product::<usize>();
        Ok((index * len, len, rest))
    }

    /// A uint8 (or bool) array's elements, in C order.
    pub fn to_u8(&self) -> Result<ArrayD<u8>, WrongDtype> {
        let v = self.u8_range(0, self.len())?;
        Ok(Self::shaped(&self.shape, v))
    }

    /// `self[index]` of a uint8 (or bool) array: the rank drops by one.
    pub fn to_u8_at(&self, index: usize) -> Result<ArrayD<u8>, SelectError> {
        let (start, len, shape) = self.sub(index)?;
        let v = self.u8_range(start, len)?;
        Ok(Self::shaped(shape, v))
    }

    fn u8_range(&self, start: usize, len: usize) -> Result<Vec<u8>, WrongDtype> {
        let end = start.saturating_add(len);
        match &*self.data {
            ArrayData::U8(v) => Ok(v.get(start..end).unwrap_or(&[]).to_vec()),
            ArrayData::Bool(v) => Ok(v
                .get(start..end)
                .unwrap_or(&[])
                .iter()
                .map(|&b| u8::from(b))
                .collect()),
            _ => Err(self.wrong("uint8")),
        }
    }

    /// An integer (or bool) array's elements as i64, in C order. Floats are refused, and so is
    /// a uint64 array holding values past `i64::MAX`.
    pub fn to_i64(&self) -> Result<ArrayD<i64>, WrongDtype> {
        let v: Option<Vec<i64>> = match &*self.data {
            ArrayData::Bool(v) => Some(v.iter().map(|&b| i64::from(b)).collect()),
            ArrayData::I8(v) => Some(v.iter().map(|&x| i64::from(x)).collect()),
            ArrayData::I16(v) => Some(v.iter().map(|&x| i64::from(x)).collect()),
            ArrayData::I32(v) => Some(v.iter().map(|&x| i64::from(x)).collect()),
            ArrayData::I64(v) => Some(v.clone()),
            ArrayData::U8(v) => Some(v.iter().map(|&x| i64::from(x)).collect()),
            ArrayData::U16(v) => Some(v.iter().map(|&x| i64::from(x)).collect()),
            ArrayData::U32(v) => Some(v.iter().map(|&x| i64::from(x)).collect()),
            ArrayData::U64(v) => v.iter().map(|&x| i64::try_from(x).ok()).collect(),
            _ => return Err(self.wrong("an integer dtype")),
        };
        match v {
            Some(v) => Ok(Self::shaped(&self.shape, v)),
            None => Err(WrongDtype {
                expected: "integers that fit in int64",
                found: "uint64 with larger values".into(),
            }),
        }
    }

    /// A string array's elements in C order: `U` arrays as they are, `S` arrays decoded as
    /// UTF-8 (refused when they are not).
    pub fn to_strings(&self) -> Result<Vec<String>, WrongDtype> {
        match &*self.data {
            ArrayData::Str(v) => Ok(v.clone()),
            ArrayData::Bytes(v) => v
                .iter()
                .map(|b| String::from_utf8(b.clone()).ok())
                .collect::<Option<Vec<String>>>()
                .ok_or(WrongDtype {
                    expected: "strings",
                    found: format!("{} holding bytes that are not UTF-8", self.dtype.name()),
                }),
            _ => Err(self.wrong("strings ('U' or 'S')")),
        }
    }
}

impl fmt::Display for NdArray {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "ndarray({}, shape={:?})", self.dtype.name(), self.shape)
    }
}
