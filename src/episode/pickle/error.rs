//! Why the pickle machine refused a stream.

/// Why a pickle was refused. Every variant names the byte offset of the opcode (or of the end
/// of the input) where it happened; its `Display` is the message shown to the user.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PickleError {
    /// The input ends before an opcode's argument, a declared length, or STOP.
    #[error("pickle ends mid-stream at byte {offset}: expected {expected}")]
    Truncated {
        /// Where the input ends (its length).
        offset: usize,
        /// What the machine was about to read.
        expected: String,
    },
    /// A byte that is no opcode of protocols 0 to 5.
    #[error("refusing to load pickle: unknown opcode 0x{byte:02x}{} at byte {offset}", printable(*byte))]
    UnknownOpcode { offset: usize, byte: u8 },
    /// A global (a class or function) outside the allowed NumPy and builtin constructs.
    #[error("refusing to load pickle: global '{module}.{name}' is not allowed")]
    GlobalNotAllowed {
        offset: usize,
        module: String,
        name: String,
    },
    /// A construct this reader refuses by design: persistent ids, out-of-band buffers,
    /// extension codes, object arrays, a protocol newer than 5.
    #[error("refusing to load pickle: {what} (at byte {offset})")]
    Refused { offset: usize, what: String },
    /// A NumPy dtype this reader does not decode (complex, datetime, structured, ...).
    #[error(
        "refusing to load pickle: unsupported dtype {dtype} at byte {offset} (supported: \
         bool, int8 to int64, uint8 to uint64, float16, float32, float64, str 'U', bytes 'S')"
    )]
    UnsupportedDtype { offset: usize, dtype: String },
    /// A structurally wrong stream: stack underflow, a missing MARK, a memo reference to
    /// nothing, arguments of the wrong type, array data of the wrong size.
    #[error("bad pickle at byte {offset} ({opcode}): {message}")]
    Malformed {
        offset: usize,
        opcode: &'static str,
        message: String,
    },
    /// Decoding would allocate more than [`super::Limits::max_bytes`], or the memo would
    /// grow past [`super::Limits::max_memo`] entries.
    #[error(
        "refusing to load pickle: {what} at byte {offset} would need {needed} {unit}, past the \
         limit of {limit}"
    )]
    TooLarge {
        offset: usize,
        what: String,
        /// What was asked for, in `unit`s.
        needed: u128,
        limit: u128,
        /// `"bytes"` or `"memo entries"`.
        unit: &'static str,
    },
    /// Nesting deeper than [`super::Limits::max_depth`] levels.
    #[error("refusing to load pickle: nesting deeper than {limit} levels at byte {offset}")]
    TooDeep { offset: usize, limit: usize },
}

impl PickleError {
    /// The byte offset in the input where the machine stopped.
    pub fn offset(&self) -> usize {
        match self {
            PickleError::Truncated { offset, .. }
            | PickleError::UnknownOpcode { offset, .. }
            | PickleError::GlobalNotAllowed { offset, .. }
            | PickleError::Refused { offset, .. }
            | PickleError::UnsupportedDtype { offset, .. }
            | PickleError::Malformed { offset, .. }
            | PickleError::TooLarge { offset, .. }
            | PickleError::TooDeep { offset, .. } => *offset,
        }
    }
}

/// ` ('c')` for a printable byte.
fn printable(byte: u8) -> String {
    if byte.is_ascii_graphic() {
        format!(" ('{}')", byte as char)
    } else {
        String::new()
    }
}
