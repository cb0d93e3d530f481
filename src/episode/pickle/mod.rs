//! A pickle machine that never executes anything.
//!
//! [`load`] runs the opcodes of pickle protocols 0 to 5 on a stack of its own and returns the
//! [`Value`] tree that `pickle.load` would have returned, as far as it is made of:
//!
//! - builtin scalars and containers: None, bool, int (any size), float, str, bytes,
//!   bytearray, list, tuple, dict, set, frozenset, `collections.OrderedDict`;
//! - NumPy arrays as `pickle.dump` writes them with NumPy 1 and 2 (`numpy.core` and
//!   `numpy._core`): `_reconstruct` + BUILD (protocols 0 to 4, and non-contiguous arrays in 5)
//!   and `_frombuffer` (protocol 5, in-band), of dtype bool, int8 to int64, uint8 to uint64,
//!   float16/32/64 (either byte order, C or Fortran order), `U` and `S` strings;
//! - NumPy scalars (`numpy.core.multiarray.scalar`) and dtypes;
//! - `_codecs.encode`, which is how protocols 0 to 2 store bytes.
//!
//! It refuses every other global by name, at the opcode that names it, before anything could
//! be called: `refusing to load pickle: global 'os.system' is not allowed`. Also refused, each
//! with its own message ([`PickleError`]): persistent ids, out-of-band buffers, the extension
//! registry, object arrays, unsupported dtypes, truncated streams, unknown opcodes, stack
//! underflow, memo references to nothing, nesting past [`Limits::max_depth`], and anything
//! that would allocate past [`Limits::max_bytes`]. A declared length is checked against what
//! is left of the input before anything is allocated for it, so a pickle that declares a
//! terabyte costs nothing. No input makes it panic or loop: every opcode consumes input, and
//! building the tree is charged to the same budget.

mod budget;
mod error;
mod machine;
mod numpy;
mod text;
mod value;

pub use error::PickleError;
pub use value::{ArrayData, DType, Element, NdArray, SelectError, Value, WrongDtype};

/// Bounds on what one [`load_with`] may use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Bytes the machine may allocate in all (stack, memo, objects, decoded arrays and the
    /// returned tree), counted as it goes and refused before allocating past it. Borrowed
    /// input is not counted.
    pub max_bytes: usize,
    /// How deeply containers may nest (and how many MARKs may be open at once).
    pub max_depth: usize,
    /// How many memo entries the pickle may make.
    pub max_memo: usize,
}

impl Limits {
    /// The default nesting bound.
    pub const DEFAULT_MAX_DEPTH: usize = 1000;
    /// The default memo bound.
    pub const DEFAULT_MAX_MEMO: usize = 1 << 22;

    /// The default limits for an input of `len` bytes: 32 bytes per input byte plus 16 MiB.
    /// A decoded array takes as many bytes as its raw data (the peak heap of loading a 3 MB
    /// episode pickle is 1.0 times its size: tests/pickle_alloc.rs); only a pickle of many
    /// tiny objects comes near the bound.
    pub fn for_input(len: usize) -> Limits {
        Limits {
            max_bytes: len.saturating_mul(32).saturating_add(16 << 20),
            max_depth: Self::DEFAULT_MAX_DEPTH,
            max_memo: Self::DEFAULT_MAX_MEMO,
        }
    }
}

/// Decodes a pickle with [`Limits::for_input`].
pub fn load(bytes: &[u8]) -> Result<Value, PickleError> {
    load_with(bytes, Limits::for_input(bytes.len()))
}

/// Decodes a pickle within `limits`.
pub fn load_with(bytes: &[u8], limits: Limits) -> Result<Value, PickleError> {
    machine::run(bytes, limits)
}

/// Whether `head` (the first bytes of a file) looks like a pickle: PROTO 2 to 5, or a
/// protocol-0/1 pickle's usual first opcode (`(`, `}`, `]`, `c`, `(`).
pub fn looks_like_pickle(head: &[u8]) -> bool {
    match head {
        [0x80, p, ..] => (2..=machine::HIGHEST_PROTOCOL).contains(p),
        [b'(' | b'}' | b']' | b'c' | b')' | b'N', ..] => true,
        _ => false,
    }
}
