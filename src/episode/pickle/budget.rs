//! What decoding a pickle may allocate: one budget that the machine and the NumPy decoder both
//! charge before they allocate.

use super::PickleError;

/// A running total of what decoding allocates, refused past its limit before allocating.
#[derive(Debug)]
pub(crate) struct Budget {
    used: usize,
    limit: usize,
    /// The offset of the opcode being run, for messages.
    pub(crate) at: usize,
}

impl Budget {
    pub(crate) fn new(limit: usize) -> Budget {
        Budget {
            used: 0,
            limit,
            at: 0,
        }
    }

    /// Counts `bytes` more, or refuses when the total would pass the limit.
    pub(crate) fn charge(&mut self, bytes: usize, what: &str) -> Result<(), PickleError> {
        match self.used.checked_add(bytes) {
            Some(total) if total <= self.limit => {
                self.used = total;
                Ok(())
            }
            _ => Err(PickleError::TooLarge {
                offset: self.at,
                what: what.to_string(),
                needed: self.used as u128 + bytes as u128,
                limit: self.limit as u128,
                unit: "bytes",
            }),
        }
    }
}
